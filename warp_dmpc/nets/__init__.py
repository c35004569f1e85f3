"""The learned parts: f_hat and V_hat networks with every evaluator of them (torch, numpy, Warp)
beside their definition, and the online update laws."""
