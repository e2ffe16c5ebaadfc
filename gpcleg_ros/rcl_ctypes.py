"""The few rcl / rcutils C calls this package makes itself, through ctypes.

rclpy 7.1.6 (the Jazzy wheels) does not expose three things the package needs: the
publisher's GID of each message (``nodes/pinned_input.py``), the ``--params-file`` list of a
context (:func:`context_params_files`) and the merged parameter overrides in rcl's order
(:func:`context_param_overrides`, for ``parameters.shadowed_overrides``). All are public rcl C API; this module binds the
libraries rclpy itself loaded (not other copies on the library path) and the structures those
calls take, laid out as in Jazzy's rcutils/allocator.h, rcutils/types/uint8_array.h,
rcutils/types/string_array.h and rcl_yaml_param_parser/types.h.
No rclpy import: the callers load rclpy first (``loaded_library`` finds rclpy's copies).
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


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


class _Array(ctypes.Structure):
    """rcl_bool_array_t, rcl_int64_array_t, rcl_double_array_t, rcl_byte_array_t: a values
    pointer and a size (rcl_yaml_param_parser/types.h); the pointer type is cast per use."""

    _fields_ = [("values", ctypes.c_void_p), ("size", ctypes.c_size_t)]


class _StringArray(ctypes.Structure):
    """rcutils_string_array_t."""

    _fields_ = [("size", ctypes.c_size_t), ("data", ctypes.POINTER(ctypes.c_char_p)),
                ("allocator", Allocator)]


class Variant(ctypes.Structure):
    """rcl_variant_t: one of its pointers is set."""

    _fields_ = [("bool_value", ctypes.POINTER(ctypes.c_bool)),
                ("integer_value", ctypes.POINTER(ctypes.c_int64)),
                ("double_value", ctypes.POINTER(ctypes.c_double)),
                ("string_value", ctypes.c_char_p),
                ("byte_array_value", ctypes.POINTER(_Array)),
                ("bool_array_value", ctypes.POINTER(_Array)),
                ("integer_array_value", ctypes.POINTER(_Array)),
                ("double_array_value", ctypes.POINTER(_Array)),
                ("string_array_value", ctypes.POINTER(_StringArray))]

    def value(self) -> object:
        """The Python value (None when no pointer is set, e.g. a YAML ``[]``)."""
        if self.bool_value:
            return bool(self.bool_value[0])
        if self.integer_value:
            return int(self.integer_value[0])
        if self.double_value:
            return float(self.double_value[0])
        if self.string_value is not None:
            return self.string_value.decode()
        for field, ctype in (("byte_array_value", ctypes.c_uint8),
                             ("bool_array_value", ctypes.c_bool),
                             ("integer_array_value", ctypes.c_int64),
                             ("double_array_value", ctypes.c_double)):
            arr = getattr(self, field)
            if arr:
                values = ctypes.cast(arr[0].values, ctypes.POINTER(ctype))
                return [values[i] for i in range(arr[0].size)]
        if self.string_array_value:
            s = self.string_array_value[0]
            return [s.data[i].decode() for i in range(s.size)]
        return None


class NodeParams(ctypes.Structure):
    """rcl_node_params_t."""

    _fields_ = [("parameter_names", ctypes.POINTER(ctypes.c_char_p)),
                ("parameter_values", ctypes.POINTER(Variant)),
                ("num_params", ctypes.c_size_t), ("capacity_params", ctypes.c_size_t)]


class Params(ctypes.Structure):
    """rcl_params_t: one entry per node name, in the order the names first appeared."""

    _fields_ = [("node_names", ctypes.POINTER(ctypes.c_char_p)),
                ("params", ctypes.POINTER(NodeParams)),
                ("num_nodes", ctypes.c_size_t), ("capacity_nodes", ctypes.c_size_t),
                ("allocator", Allocator)]


_RCL_ARGS: ctypes.CDLL | None = None


def _rcl_arguments_calls() -> ctypes.CDLL:
    """librcl with the three rcl_arguments_* calls used here bound, once."""
    global _RCL_ARGS
    if _RCL_ARGS is None:
        rcl = loaded_library("rcl")
        rcl.rcl_arguments_get_param_files_count.argtypes = [ctypes.c_void_p]
        rcl.rcl_arguments_get_param_files_count.restype = ctypes.c_int
        rcl.rcl_arguments_get_param_files.argtypes = [
            ctypes.c_void_p, Allocator, ctypes.POINTER(ctypes.POINTER(ctypes.c_void_p))]
        rcl.rcl_arguments_get_param_files.restype = ctypes.c_int
        rcl.rcl_arguments_get_param_overrides.argtypes = [
            ctypes.c_void_p, ctypes.POINTER(ctypes.POINTER(Params))]
        rcl.rcl_arguments_get_param_overrides.restype = ctypes.c_int
        fini = loaded_library("rcl_yaml_param_parser").rcl_yaml_node_struct_fini
        fini.argtypes = [ctypes.POINTER(Params)]
        fini.restype = None
        _RCL_ARGS = rcl
    return _RCL_ARGS


def _with_arguments(context: object, read: Callable[[int], T]) -> T:
    """``read(rcl_arguments_t *)`` on a context's global arguments. ``context.handle.pointer``
    is the ``rcl_context_t *``, and ``global_arguments`` is that struct's first member
    (rcl/context.h), so the pointer is also the ``rcl_arguments_t *``. RuntimeError when the
    context is not initialised."""
    handle = getattr(context, "handle", None)
    if handle is None:
        raise RuntimeError("context is not initialised")
    with handle:
        return read(handle.pointer)


def context_params_files(context: object) -> list[str]:
    """The ``--params-file`` paths given to ``rclpy.init(args=..., context=context)``.

    rclpy keeps no copy of the arguments (``Context`` has none, ``Context.init`` hands them
    to rcl), and its C extension exposes no accessor, so this asks rcl itself through its
    public C API: ``rcl_arguments_get_param_files``. Raises OSError/AttributeError/
    RuntimeError when that is not possible (the caller then checks what it can without)."""
    rcl = _rcl_arguments_calls()

    def read(ptr: int) -> list[str]:
        n = rcl.rcl_arguments_get_param_files_count(ptr)
        if n <= 0:
            return []
        alloc = default_allocator()
        files = ctypes.POINTER(ctypes.c_void_p)()
        if rcl.rcl_arguments_get_param_files(ptr, alloc, ctypes.byref(files)) != 0:
            raise RuntimeError("rcl_arguments_get_param_files failed")
        free = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)(alloc.deallocate)
        out = []
        for i in range(n):
            out.append(ctypes.string_at(files[i]).decode())
            free(files[i], alloc.state)
        free(ctypes.cast(files, ctypes.c_void_p), alloc.state)
        return out

    return _with_arguments(context, read)


def context_param_overrides(context: object) -> list[tuple[str, list[tuple[str, object]]]]:
    """The parameter overrides of a context's arguments (every ``--params-file`` and ``-p``
    given to ``rclpy.init``, merged as rcl merges them): ``[(node name, [(parameter,
    value), ...]), ...]`` in rcl's order, which is the order in which rclpy applies them to a
    node (``rcl_arguments_get_param_overrides``)."""
    rcl = _rcl_arguments_calls()

    def read(ptr: int) -> list[tuple[str, list[tuple[str, object]]]]:
        out = ctypes.POINTER(Params)()
        if rcl.rcl_arguments_get_param_overrides(ptr, ctypes.byref(out)) != 0:
            raise RuntimeError("rcl_arguments_get_param_overrides failed")
        if not out:
            return []
        try:
            p = out[0]
            result = []
            for i in range(p.num_nodes):
                node = p.params[i]
                result.append((p.node_names[i].decode(),
                               [(node.parameter_names[j].decode(),
                                 node.parameter_values[j].value())
                                for j in range(node.num_params)]))
            return result
        finally:
            loaded_library("rcl_yaml_param_parser").rcl_yaml_node_struct_fini(out)

    return _with_arguments(context, read)
