"""Plain-data snapshots of simulator envs, for ChunkVecEnv.get_state / set_state.

A snapshot holds only numpy arrays, Python numbers/bools/str/None and lists/tuples/dicts of them, so
it survives `state_to_tensors` -> torch.save -> torch.load(weights_only=True) -> `state_from_tensors`.
Two parts make up one sub-env's snapshot:

- `object_state(root, ...)`: the plain-data instance attributes of a Python object graph (wrappers,
  the unwrapped env, controllers, ...), walked through attributes whose class comes from chosen
  modules. numpy Generators are kept as their bit-generator state, numpy scalars keep their dtype.
  Attributes holding anything else (functions, spaces, simulator handles) are taken to be fixed at
  construction and are not saved.
- `mj_state(model, data)`: MuJoCo's full integration state (mj_getState with mjSTATE_INTEGRATION:
  time, qpos, qvel, act, plugin state, ctrl, applied forces, eq_active, mocap pose, userdata and the
  solver warm start), the derived quantities an env may read before its next mj_step (poses, forces,
  sensors; after mj_step they lag the state by one substep, so mj_forward would not reproduce them),
  and the model fields tasks move at reset (body/site poses).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np

_BIT_GENERATORS = {"PCG64": np.random.PCG64, "PCG64DXSM": np.random.PCG64DXSM, "MT19937": np.random.MT19937,
                   "Philox": np.random.Philox, "SFC64": np.random.SFC64}
_SCALARS = (bool, int, float, str, type(None))
_NOT_PLAIN = object()

# MjData fields computed by mj_step / mj_rnePostConstraint that env code may read between steps.
MJ_DERIVED = ("qacc", "act_dot", "xpos", "xquat", "xmat", "xipos", "ximat", "xanchor", "xaxis",
              "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat", "subtree_com",
              "cdof", "cinert", "cvel", "cdof_dot", "cacc", "cfrc_int", "cfrc_ext", "ten_length",
              "ten_velocity", "actuator_length", "actuator_velocity", "actuator_force", "qfrc_bias",
              "qfrc_passive", "qfrc_actuator", "qfrc_smooth", "qacc_smooth", "qfrc_constraint", "qM",
              "qLD", "qLDiagInv", "sensordata", "subtree_linvel", "subtree_angmom", "energy")
# MjModel fields that tasks rewrite at reset (Meta-World moves bodies and goal sites).
MJ_MODEL_FIELDS = ("body_pos", "body_quat", "site_pos", "site_quat")


def generator_from_state(state: dict) -> np.random.Generator:
    """A numpy Generator with the given `bit_generator.state` (one of numpy's bit generators)."""
    gen = np.random.Generator(_BIT_GENERATORS[state["bit_generator"]]())
    gen.bit_generator.state = state
    return gen


def to_plain(value: Any) -> Any:
    """A plain-data copy of `value`, or `_NOT_PLAIN` if it holds anything else. Tagged dicts keep
    numpy scalars ({"__np__": 0-d array}), Generators ({"__generator__": state}) and object arrays
    of plain items ({"__object_array__": flat items, "shape": shape}) restorable."""
    if isinstance(value, np.generic):  # before _SCALARS: np.float64 is a float subclass
        return {"__np__": np.asarray(value)} if value.dtype.kind in "biufc" else _NOT_PLAIN
    if type(value) in _SCALARS:  # exact types: an IntEnum, say, is left out like other objects
        return value
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "biufc":
            return value.copy()
        if value.dtype.kind == "O":  # e.g. robosuite's DeltaBuffer of None torques
            items = [to_plain(v) for v in value.ravel()]
            return (_NOT_PLAIN if any(v is _NOT_PLAIN for v in items)
                    else {"__object_array__": items, "shape": list(value.shape)})
        return _NOT_PLAIN
    if isinstance(value, np.random.Generator):
        return {"__generator__": value.bit_generator.state}
    if type(value) in (list, tuple):
        items = [to_plain(v) for v in value]
        return _NOT_PLAIN if any(v is _NOT_PLAIN for v in items) else type(value)(items)
    if type(value) in (dict, OrderedDict):
        if not all(isinstance(k, (str, int)) for k in value):
            return _NOT_PLAIN
        items = {k: to_plain(v) for k, v in value.items()}
        return _NOT_PLAIN if any(v is _NOT_PLAIN for v in items.values()) else items
    return _NOT_PLAIN


def from_plain(value: Any) -> Any:
    """Invert `to_plain` (arrays are copied; OrderedDicts come back as dicts)."""
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, dict):
        if value.keys() == {"__np__"}:
            return np.asarray(value["__np__"])[()]
        if value.keys() == {"__generator__"}:
            return generator_from_state(value["__generator__"])
        if value.keys() == {"__object_array__", "shape"}:
            arr = np.empty(len(value["__object_array__"]), dtype=object)
            arr[:] = [from_plain(v) for v in value["__object_array__"]]
            return arr.reshape(value["shape"])
        return {k: from_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(from_plain(v) for v in value)
    return value


def _same(cur: Any, new: Any) -> bool:
    """Whether `cur` already equals `new` exactly (same type, dtype, shape and bits)."""
    if type(cur) is not type(new):
        return False
    if isinstance(new, np.ndarray):
        if new.dtype.kind == "O" or cur.dtype.kind == "O":
            return False
        return cur.dtype == new.dtype and cur.shape == new.shape and cur.tobytes() == new.tobytes()
    if isinstance(new, (list, tuple)):
        return len(cur) == len(new) and all(_same(a, b) for a, b in zip(cur, new))
    if isinstance(new, dict):
        return cur.keys() == new.keys() and all(_same(cur[k], new[k]) for k in new)
    if isinstance(new, np.random.Generator):
        return False
    return bool(cur == new) or (cur != cur and new != new)  # NaN == NaN here


def _set_attr(obj: Any, name: str, saved: Any) -> None:
    """Write one saved attribute back: in place into an existing Generator, dict or list (keeping
    its type and other references to it) or into an existing array that is a view (of simulator
    memory, say) so the view stays live; else rebind a copy."""
    attrs = vars(obj)
    cur, new = attrs.get(name, _NOT_PLAIN), from_plain(saved)
    if _same(cur, new):
        return
    if isinstance(cur, np.random.Generator) and isinstance(new, np.random.Generator):
        cur.bit_generator.state = new.bit_generator.state
    elif isinstance(cur, dict) and isinstance(new, dict):
        cur.clear()
        cur.update(new)
    elif type(cur) is list and type(new) is list:
        cur[:] = new
    elif (isinstance(cur, np.ndarray) and isinstance(new, np.ndarray) and cur.base is not None
          and cur.flags.writeable and cur.shape == new.shape and cur.dtype == new.dtype):
        cur[...] = new
    else:
        attrs[name] = new


def _walkable(value: Any, include: tuple[str, ...], exclude: tuple[str, ...]) -> bool:
    mod = type(value).__module__ or ""
    return hasattr(value, "__dict__") and mod.startswith(include) and not mod.startswith(exclude)


def object_state(root: Any, include: tuple[str, ...], exclude: tuple[str, ...] = (),
                 skip: frozenset[str] = frozenset(), _seen: set[int] | None = None) -> dict:
    """Plain-data attributes of `root` and, recursively, of the objects it holds (directly or in
    lists/tuples/dicts) whose class module starts with one of `include` and none of `exclude`.
    Each object is saved once, at the first path that reaches it. Attribute names in `skip` are
    left out. -> {"attrs": {name: plain}, "objs": {name: node}, "items": {name: {key: node}}}."""
    seen = set() if _seen is None else _seen
    seen.add(id(root))
    node: dict[str, dict] = {"attrs": {}, "objs": {}, "items": {}}
    for name, value in vars(root).items():
        if name in skip:
            continue
        plain = to_plain(value)
        if plain is not _NOT_PLAIN:
            node["attrs"][name] = plain
        elif _walkable(value, include, exclude):
            if id(value) not in seen:
                node["objs"][name] = object_state(value, include, exclude, skip, seen)
        elif isinstance(value, (list, tuple, dict)):
            pairs = value.items() if isinstance(value, dict) else enumerate(value)
            kids = {str(k): object_state(v, include, exclude, skip, seen) for k, v in pairs
                    if isinstance(k, (str, int)) and _walkable(v, include, exclude) and id(v) not in seen}
            if kids:
                node["items"][name] = kids
    return node


def restore_object(root: Any, node: dict) -> None:
    """Write an `object_state` snapshot back into an object graph built the same way."""
    for name, saved in node["attrs"].items():
        _set_attr(root, name, saved)
    for name, child in node["objs"].items():
        restore_object(vars(root)[name], child)
    for name, kids in node["items"].items():
        container = vars(root)[name]
        for key, child in kids.items():
            restore_object(container[key] if isinstance(container, dict) else container[int(key)], child)


def mj_state(model: Any, data: Any) -> dict:
    """MjData integration state + derived fields + reset-time model fields of one MuJoCo sim."""
    import mujoco

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return {"spec": int(spec), "state": state,
            "derived": {f: np.array(getattr(data, f)) for f in MJ_DERIVED if hasattr(data, f)},
            "model": {f: np.array(getattr(model, f)) for f in MJ_MODEL_FIELDS}}


def mj_restore(model: Any, data: Any, snap: dict) -> None:
    """Inverse of `mj_state`, in place (other references to `model` and `data` stay valid)."""
    import mujoco

    for f, v in snap["model"].items():
        getattr(model, f)[...] = v
    for f, v in snap["derived"].items():
        getattr(data, f)[...] = v
    mujoco.mj_setState(model, data, np.asarray(snap["state"], dtype=np.float64), snap["spec"])


GYM_INCLUDE = ("gymnasium.", "metaworld.")
GYM_EXCLUDE = ("gymnasium.spaces", "gymnasium.envs.registration", "gymnasium.envs.mujoco.mujoco_rendering")


def gym_mujoco_snapshot(env: Any) -> dict:
    """One gymnasium MuJoCo env (any wrapper stack): the wrappers' and the env's plain attributes
    (TimeLimit._elapsed_steps, OrderEnforcing._has_reset, np_random, episode variables, ...) and the
    MuJoCo state of env.unwrapped."""
    u = env.unwrapped
    return {"objects": object_state(env, GYM_INCLUDE, GYM_EXCLUDE), "mj": mj_state(u.model, u.data)}


def gym_mujoco_restore(env: Any, snap: dict) -> None:
    """Inverse of `gym_mujoco_snapshot` into an env built (and reset) the same way."""
    u = env.unwrapped
    restore_object(env, snap["objects"])
    mj_restore(u.model, u.data, snap["mj"])
