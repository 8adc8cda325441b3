"""Import open3d with libusb preloaded (open3d 0.20 links libusb-1.0.so.0 at import)."""

from __future__ import annotations

import ctypes
import functools


@functools.cache
def open3d():
    import libusb_package

    path = libusb_package.get_library_path()
    if path is not None:
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    import open3d as o3d

    return o3d
