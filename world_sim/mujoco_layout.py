"""Byte offsets of the few mjData and mjContact fields that the compiled physics loop reads.

The loop runs MuJoCo's C functions on raw addresses (see world.py), so to read a step's
contacts and constraint rows it needs to know where they lie in mjData. The offsets are laid
out with ctypes from the struct declarations that the MuJoCo bindings ship
(``mujoco.introspect``, generated from the same headers as the library), and
``check_layout`` compares them with the bindings' own views of a live mjData.
"""

from __future__ import annotations

import ctypes

import mujoco
import numpy as np
from mujoco.introspect import ast_nodes, structs

_SCALARS = {
    "mjtNum": ctypes.c_double, "double": ctypes.c_double, "float": ctypes.c_float, "int": ctypes.c_int,
    "unsigned int": ctypes.c_uint, "mjtSize": ctypes.c_int64, "int64_t": ctypes.c_int64, "uint64_t": ctypes.c_uint64,
    "size_t": ctypes.c_size_t, "uintptr_t": ctypes.c_size_t, "mjtBool": ctypes.c_ubyte, "mjtByte": ctypes.c_ubyte,
    "char": ctypes.c_char,
}
_structs: dict[str, type[ctypes.Structure]] = {}


def _ctype(declared) -> type:
    if isinstance(declared, ast_nodes.PointerType):
        return ctypes.c_void_p
    if isinstance(declared, ast_nodes.ArrayType):
        element = _ctype(declared.inner_type)
        for extent in reversed(declared.extents):
            element = element * extent
        return element
    if isinstance(declared, ast_nodes.ValueType):
        if declared.name in _SCALARS:
            return _SCALARS[declared.name]
        if declared.name in structs.STRUCTS:
            return _struct(declared.name)
        if declared.name.startswith("mjt"):  # an enum
            return ctypes.c_int
    raise TypeError(f"no ctypes type for MuJoCo's {declared!r}")


def _struct(name: str) -> type[ctypes.Structure]:
    if name not in _structs:
        fields = [(f.name, _ctype(f.type)) for f in structs.STRUCTS[name].fields]
        _structs[name] = type(name, (ctypes.Structure,), {"_fields_": fields})
    return _structs[name]


NCON, NEFC, CONTACT, EFC_VEL, EFC_AREF, CONTACT_SIZE, CONTACT_DIM, CONTACT_EFC_ADDRESS = range(8)
"""Indices into contact_layout()."""


def contact_layout() -> np.ndarray:
    """Byte offsets (int64): mjData's ncon, nefc and its pointers contact, efc_vel and efc_aref;
    the size of an mjContact and the offsets of its dim and efc_address."""
    data, contact = _struct("mjData"), _struct("mjContact")
    return np.array([data.ncon.offset, data.nefc.offset, data.contact.offset, data.efc_vel.offset,
                     data.efc_aref.offset, ctypes.sizeof(contact), contact.dim.offset, contact.efc_address.offset],
                    dtype=np.int64)


_PROBE = """<mujoco><worldbody><geom type="plane" size="1 1 0.1"/>
<body pos="0 0 0.099"><freejoint/><geom type="box" size="0.1 0.1 0.1"/></body></worldbody></mujoco>"""
"""A box resting on a plane (four contacts) on which contact_layout() is checked."""


def checked_contact_layout() -> np.ndarray:
    """contact_layout(), checked (check_layout) on a box resting on a plane."""
    model = mujoco.MjModel.from_xml_string(_PROBE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    layout = contact_layout()
    check_layout(data, layout)
    return layout


def check_layout(data: mujoco.MjData, layout: np.ndarray) -> None:
    """Raise RuntimeError unless ``layout`` reads ``data``'s counts and arrays where the bindings
    see them; ``data`` must hold at least one contact (e.g. a robot standing on the ground)."""
    if data.ncon == 0:
        raise ValueError("check_layout needs an mjData with contacts")

    def read(offset: int, ctype: type) -> int:
        return ctype.from_address(data._address + int(offset)).value

    contacts = read(layout[CONTACT], ctypes.c_uint64)
    last = contacts + (data.ncon - 1) * int(layout[CONTACT_SIZE])
    found = {
        "ncon": (read(layout[NCON], ctypes.c_int), data.ncon),
        "nefc": (read(layout[NEFC], ctypes.c_int), data.nefc),
        "efc_vel": (read(layout[EFC_VEL], ctypes.c_uint64), data.efc_vel.ctypes.data),
        "efc_aref": (read(layout[EFC_AREF], ctypes.c_uint64), data.efc_aref.ctypes.data),
        "contact": (contacts, data.contact.dist.ctypes.data),
        "contact size": (int(layout[CONTACT_SIZE]), data.contact.dist.strides[0]),
        "last contact's dim": (ctypes.c_int.from_address(last + int(layout[CONTACT_DIM])).value, data.contact.dim[-1]),
        "last contact's efc_address": (ctypes.c_int.from_address(last + int(layout[CONTACT_EFC_ADDRESS])).value,
                                       data.contact.efc_address[-1]),
    }
    wrong = [name for name, (read_here, bindings) in found.items() if read_here != bindings]
    if wrong:
        raise RuntimeError(f"MuJoCo {mujoco.__version__}: the struct layout read from mujoco.introspect does not "
                           f"match the library for {', '.join(wrong)}")
