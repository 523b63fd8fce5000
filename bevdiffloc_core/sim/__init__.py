"""Synthetic benchmark: procedural town, simulated HDL-32E, drives, benchmark bags."""

from .benchmark import BenchmarkConfig, Sequence, SequenceSimulator, make_protocol, write_sequence
from .drive import Drive, DriveConfig, Route, drive_route, random_route
from .lidar import LidarConfig, LidarSimulator, Obstacles, Scan
from .town import Day, StreetGraph, Town, TownConfig, build_town

__all__ = [
    "BenchmarkConfig",
    "Sequence",
    "SequenceSimulator",
    "make_protocol",
    "write_sequence",
    "Drive",
    "DriveConfig",
    "Route",
    "drive_route",
    "random_route",
    "LidarConfig",
    "LidarSimulator",
    "Obstacles",
    "Scan",
    "Day",
    "StreetGraph",
    "Town",
    "TownConfig",
    "build_town",
]
