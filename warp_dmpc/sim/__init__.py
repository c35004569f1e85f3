"""The simulated world: the disturbed MuJoCo plant, disturbances, scenarios, Cartesian paths and
their joint references, the closed-loop episode (the one place a controller meets the plant) and
tracking metrics."""
