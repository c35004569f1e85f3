"""Controllers: the `Controller` protocol and the registry of named controllers; computed torque,
the self-adaptive dynamic inversion (observer and update law) and the MPC cascade. A controller
never imports the plant."""
