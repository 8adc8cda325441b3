"""bevbuild: open-vocabulary BEV world-model datasets from LiDAR logs."""

__version__ = "0.1.0"
