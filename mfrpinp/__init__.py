"""MFR-PINP: a learned, calibrated state estimator for ground robots, over Zenoh."""

__version__ = "0.1.0"
