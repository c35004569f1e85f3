"""Robot models shipped with the package and the serial-chain reader."""

from warp_dmpc.robots.model import (
    FLANGE_SITE,
    MODELS_DIR,
    SHIPPED_ROBOTS,
    RobotModel,
    as_robot,
    dataset_robot,
    load_mjmodel,
    resolve_mjcf,
)

__all__ = ["FLANGE_SITE", "MODELS_DIR", "SHIPPED_ROBOTS", "RobotModel", "as_robot", "dataset_robot", "load_mjmodel", "resolve_mjcf"]
