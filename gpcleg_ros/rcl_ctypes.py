"""The few rcl / rcutils C calls this package makes itself, through ctypes.

rclpy 7.1.6 (the Jazzy wheels) does not expose two things the safety layer needs: the
publisher's GID of each message (``nodes/pinned_input.py``) and the ``--params-file`` list of
a context (``parameters.context_params_files``). Both are public rcl C API; this module binds
the libraries rclpy itself loaded (not other copies on the library path) and the structures
those calls take, laid out as in Jazzy's rcutils/allocator.h and rcutils/types/uint8_array.h.
No rclpy import: the callers load rclpy first.
"""

from __future__ import annotations

import ctypes


class Allocator(ctypes.Structure):
    """rcutils_allocator_t."""

    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p),
                ("reallocate", ctypes.c_void_p), ("zero_allocate", ctypes.c_void_p),
                ("state", ctypes.c_void_p)]


class Uint8Array(ctypes.Structure):
    """rcutils_uint8_array_t (= rcl_serialized_message_t)."""

    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", Allocator)]


_LIBS: dict[str, ctypes.CDLL] = {}


def loaded_library(stem: str) -> ctypes.CDLL:
    """The copy of ``lib<stem>.so`` this process already loaded (rclpy's), else by soname."""
    lib = _LIBS.get(stem)
    if lib is not None:
        return lib
    path = f"lib{stem}.so"
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                p = line.rsplit(None, 1)[-1]
                if p.endswith(f"/lib{stem}.so") or f"/lib{stem}.so." in p:
                    path = p
                    break
    except OSError:
        pass
    lib = ctypes.CDLL(path)
    _LIBS[stem] = lib
    return lib


def default_allocator() -> Allocator:
    """rcutils_get_default_allocator()."""
    fn = loaded_library("rcutils").rcutils_get_default_allocator
    fn.restype = Allocator
    return fn()
