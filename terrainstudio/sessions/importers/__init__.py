"""Importers: ROS1 / ROS2 bags and MCAP, point-cloud files, RGB-D image folders, elevation rasters -> sessions.

    >>> from terrainstudio.sessions.importers import import_bag, import_clouds, import_dem, inspect_bag
"""

from .errors import ImporterError

__all__ = ["ImporterError", "import_bag", "inspect_bag", "BagImportConfig", "import_clouds", "import_dem", "import_rgbd", "MapConfig"]


def __getattr__(name):  # lazy: rosbags / open3d / laspy load only when used
    if name in ("import_bag", "inspect_bag", "BagImportConfig"):
        from . import bag

        return getattr(bag, name)
    if name == "import_clouds":
        from .clouds import import_clouds

        return import_clouds
    if name == "import_rgbd":
        from .rgbd import import_rgbd

        return import_rgbd
    if name == "import_dem":
        from .raster import import_dem

        return import_dem
    if name == "MapConfig":
        from .maps import MapConfig

        return MapConfig
    raise AttributeError(name)
