"""MuJoCo Warp behind the physics-backend interface: all envs as one batch of worlds on a Warp device.

``WarpBackend`` takes what ``RolloutBackend`` takes (the domain-randomised model variants, the env count,
the substeps per policy step) and returns the same arrays: the state in ``mjSTATE_FULLPHYSICS`` layout
after every substep and the sensors of every substep. So ``training.env`` runs on it unchanged
(``physics="warp"``, ``--physics warp``) and a policy trained on one backend runs on the other.
mujoco-warp is imported on first use (``import_mujoco_warp``): the rest of training never needs it.

How the variants reach Warp. The variants are one model with a few different numbers (torso mass and
CoM, friction, gains, force limits), so the model goes to the device once (``mujoco_warp.put_model`` of
variant 0) and each ``Model`` field that MuJoCo Warp can batch (its spec starts with ``*``) and that
differs between the variants, or that training's randomisation and gain curriculum write
(``DR_FIELDS``), gets a leading world dimension of ``num_envs``: world i holds env i's variant's values.
The gain curriculum (``KuavoLocoEnv.set_gain_blend``) writes the variants in place and
``mujoco.rollout`` reads them as they are at each call, so this backend re-reads those fields from the
variants every step and uploads them when they or the env -> variant map changed. Any other field
must be the same in every variant (checked here), and so must the options.

Physics settings, chosen so that both backends integrate the same equations:
- the model's own options are kept (solver, cone, integrator, iterations, impratio, ...). MuJoCo Warp
  does not implement the PGS solver, the RK4 integrator, the multiccd/override/fwdinv enable flags or
  the midphase/autoreset disable flags, nor plugins, some sensor and geom types, noslip with the discrete
  integrator or fisheye cameras; ``put_model`` rejects them and this module re-raises that as
  ``WarpUnsupported`` naming the feature (also for state beyond time/qpos/qvel/act, see
  ``_check_state_size``). This robot's model (Newton, pyramidal cone, implicitfast) is supported.
- box-box pairs (the feet on stair and beam boxes) go through MuJoCo Warp's primitive box-box routine,
  which finds the contacts MuJoCo's ``mjc_BoxBox`` finds; its default general convex routine finds
  others (4 points under a foot over a stair's nose where MuJoCo finds 2) and the trajectories parted
  within a few policy steps. Set by ``DisableBit.NATIVECCD`` on the Warp model only: in MuJoCo Warp that
  bit chooses just this, and its other convex pairs (meshes, cylinders) run its GJK/EPA either way;
- what differs and cannot be changed: MuJoCo Warp computes in float32 (MuJoCo in float64), raises the
  solver tolerance to at least 1e-6 and finds contacts with its own broadphase (all pairs here);
  ``tests/training/test_warp_backend.py`` measures what that leaves (micrometres over 0.2 s);
- like ``mujoco.rollout`` (which zeroes ``qacc_warmstart`` when given no warm start) each policy step
  starts the solver cold, each substep warm-starts from the previous one, and a substep's sensor data is
  what that ``mj_step`` computed (before its integration).

Contact capacity. MuJoCo Warp allocates contacts and constraint rows up front: ``nconmax`` contacts per
world (pooled over all worlds: one world may use more if others use fewer) and ``njmax`` constraint
rows per world (a hard limit). The defaults (``contact_capacity``) come from the model: every robot
collision geom on a terrain geom at once with its pair type's most contacts (8 for a box on a box - a
foot or the torso on a stair -, 2 for the capsules and spheres), 66 for the Kuavo; and as rows, 4 per
such contact (pyramidal cone, condim 3: 2 * (condim - 1)) plus one per limited joint, one per dof with
friction loss (the Kuavo's 28 joints: 28 rows always) and 6 per equality, 320 for the Kuavo. Measured
with MuJoCo on the cpu preset's terrain grid (5 levels, pyramid stairs, hills), 64 robots under random
actions falling and resetting for 150 policy steps: at most 9 contacts and 64 rows in a world, 1.8
contacts on average, so the rows have a margin of 5 and the pooled contacts of 36. A world that still
overflows (a robot lying across a flight of stairs) raises ``WarpCapacityError`` after the step, naming
the size to raise: nothing is dropped silently.

Devices and copies. The device is Warp's preferred one (the first CUDA GPU, else the CPU device) unless
given. The env's logic is numpy on the host, so states and controls go in and results come out as host
arrays. On the CPU device those are the Warp arrays' own memory (``array.numpy()`` views, no copies);
on CUDA they go through pinned host mirrors with ``wp.copy`` on Warp's stream (ordered with its launches,
which torch views on torch's stream would not be), and the substep loop is captured once as a CUDA
graph and replayed. The CUDA path has not yet been run on a GPU (none here): first use should compare
it with the CPU device (the test does, on whatever device Warp prefers).
"""
from __future__ import annotations

import dataclasses
import importlib
import os
from types import ModuleType
from typing import Any, Sequence

import mujoco
import numpy as np

from training.physics_backend import StateLayout

# Model fields that training's domain randomisation (``KuavoLocoEnv._build_models``) or its gain
# curriculum (``set_gain_blend``) write: always per world, so later in-place edits reach the device even
# when the variants start out alike; plus the usual randomisation targets of other trainers.
DR_FIELDS = ("body_mass", "body_ipos", "body_inertia", "geom_friction", "actuator_gainprm", "actuator_biasprm",
             "actuator_forcerange", "dof_damping", "dof_armature", "dof_frictionloss")

# The per-world overflow bits that mean "the allocation was too small" (not the solver's iteration caps).
_CAPACITY_BITS = ("NEFC", "NJMAX_NNZ", "BROADPHASE", "NARROWPHASE", "CCD")

_WARP_MODULES = ("warp", "mujoco_warp")  # imported on first use, in this order
_MISSING_HINT = (f"the warp physics needs the mujoco-warp package of the installed MuJoCo's version: "
                 f"pip install mujoco-warp=={mujoco.__version__}")


class WarpUnavailable(ImportError):
    """mujoco-warp (or warp-lang) cannot be imported."""


class WarpUnsupported(ValueError):
    """The model uses a feature MuJoCo Warp does not implement, or the variants cannot be batched."""


class WarpCapacityError(RuntimeError):
    """A world needed more contacts or constraint rows than were allocated."""


def import_mujoco_warp() -> tuple[ModuleType, ModuleType]:
    """``(warp, mujoco_warp)``, imported on first use so the rest of training never needs them."""
    try:
        wp, mjw = (importlib.import_module(name) for name in _WARP_MODULES)
    except ImportError as e:  # also a broken install (a missing shared library of warp-lang)
        raise WarpUnavailable(f"{_MISSING_HINT} ({e})") from e
    wp.config.log_level = wp.LOG_WARNING  # not a line per kernel module loaded: training prints its own progress
    version = getattr(mjw, "__version__", "unknown")
    if version.split(".")[0] != mujoco.__version__.split(".")[0]:  # MuJoCo Warp reads MjModel's fields by name
        raise WarpUnavailable(f"mujoco-warp {version} does not match mujoco {mujoco.__version__}: {_MISSING_HINT}")
    return wp, mjw


def rank_device(wp: ModuleType) -> str | None:
    """``cuda:<LOCAL_RANK>`` (modulo the GPUs there are) under torchrun on a machine with CUDA devices, so
    that each rank steps its worlds on a GPU of its own; None otherwise (Warp's preferred device)."""
    local = os.environ.get("LOCAL_RANK")
    if local is None or not wp.is_cuda_available():
        return None
    return f"cuda:{int(local) % max(1, wp.get_cuda_device_count())}"


def batchable_fields(mjw: ModuleType) -> tuple[str, ...]:
    """Names of the ``mujoco_warp.Model`` array fields with a leading world dimension (spec ``*``)."""
    names = []
    for f in dataclasses.fields(mjw.Model):
        shape = getattr(f.type, "shape", ())
        if shape and shape[0] == "*":
            names.append(f.name)
    return tuple(names)


def differing_fields(variants: Sequence[mujoco.MjModel], names: Sequence[str]) -> list[str]:
    """The fields among ``names`` whose values are not the same in every variant."""
    base = variants[0]
    out = []
    for name in names:
        ref = getattr(base, name, None)
        if ref is None:
            continue
        if any(not np.array_equal(np.asarray(ref), np.asarray(getattr(v, name))) for v in variants[1:]):
            out.append(name)
    return out


def contact_capacity(model: mujoco.MjModel) -> tuple[int, int]:
    """Default ``(nconmax, njmax)`` per world: see the module docstring for the rule and its margins."""
    robot = [g for g in range(model.ngeom)
             if model.geom_bodyid[g] != 0 and (model.geom_contype[g] or model.geom_conaffinity[g])]
    boxes = sum(int(model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX) for g in robot)
    nconmax = 8 * boxes + 2 * (len(robot) - boxes)
    rows = 4 * nconmax + int(model.jnt_limited.sum()) + int((model.dof_frictionloss > 0).sum()) + 6 * model.neq
    return int(nconmax), int(rows)


class WarpBackend:
    """N envs as N MuJoCo Warp worlds: the ``PhysicsBackend`` protocol of ``training.physics_backend``.

    ``device``: a Warp device name ("cpu", "cuda:0"; default the rank's GPU under torchrun, else Warp's
    preferred). ``nconmax``/``njmax``:
    contacts and constraint rows per world (default ``contact_capacity``). ``graph``: capture the substep
    loop as a CUDA graph on CUDA devices (ignored on the CPU device)."""

    def __init__(self, variants: Sequence[mujoco.MjModel], num_envs: int, nstep: int, device: str | None = None,
                 nconmax: int | None = None, njmax: int | None = None, graph: bool = True):
        self.wp, self.mjw = import_mujoco_warp()
        self.variants = list(variants)
        base = self.variants[0]
        self._check_variants(self.variants)
        self.layout = StateLayout(base)
        self.nstate, self.nsensor, self.nstep, self.num_envs = self.layout.nstate, base.nsensordata, nstep, num_envs
        self._check_state_size(base)
        self.variant_of_env = np.arange(num_envs) % len(self.variants)
        device = device if device is not None else rank_device(self.wp)
        self.device = self.wp.get_device(device) if device is not None else self.wp.get_preferred_device()
        default_con, default_rows = contact_capacity(base)
        self.nconmax, self.njmax = nconmax or default_con, njmax or default_rows
        with self.wp.ScopedDevice(self.device):
            self.fields = self._world_fields(self.variants)
            self.model = self._put_model(base)
            self.data = self.mjw.make_data(base, nworld=num_envs, nconmax=self.nconmax, njmax=self.njmax)
            self._allocate_io()
        self._tables: dict[str, np.ndarray] = {}  # per field, the variants' values as last uploaded
        self._assigned = False  # whether the per-world fields follow the current env -> variant map
        self._graph: Any = None
        self._use_graph = graph and self.device.is_cuda
        self._state_host = np.zeros((num_envs, nstep, self.nstate))
        self._sens_host = np.zeros((num_envs, nstep, self.nsensor))
        self.last_overflow = np.zeros(num_envs, dtype=np.int64)  # each world's overflow bits of the last step

    # --- construction -----------------------------------------------------------------------
    @staticmethod
    def _check_variants(variants: Sequence[mujoco.MjModel]) -> None:
        """One set of options and sizes for all worlds: MuJoCo Warp batches arrays, not options."""
        base = variants[0]
        sizes = ("nq", "nv", "nu", "na", "ngeom", "nbody", "nsensordata")
        for k, v in enumerate(variants[1:], 1):
            for name in ("timestep", "integrator", "cone", "solver", "iterations", "ls_iterations", "impratio",
                         "disableflags", "enableflags", "noslip_iterations", "jacobian", "tolerance"):
                if getattr(v.opt, name) != getattr(base.opt, name):
                    raise WarpUnsupported(f"model variant {k} has opt.{name} {getattr(v.opt, name)!r}, variant 0 "
                                          f"{getattr(base.opt, name)!r}: the warp backend steps every world with one "
                                          f"set of options")
            if any(getattr(v, n) != getattr(base, n) for n in sizes):
                raise WarpUnsupported(f"model variant {k} differs in size from variant 0 ({', '.join(sizes)})")

    def _check_state_size(self, base: mujoco.MjModel) -> None:
        """The state vector must be time, qpos, qvel and act only: what this backend reads and writes directly.

        (``mujoco_warp.get_state`` would assemble any state, but it builds its kernel anew on every call,
        ~10 ms of Python per substep on the CPU device: more than the physics of 64 worlds.)"""
        if base.npluginstate:
            raise WarpUnsupported("the model has plugin state; MuJoCo Warp supports no plugins")
        if self.nstate != 1 + base.nq + base.nv + base.na:
            raise WarpUnsupported(f"the model's full physics state has {self.nstate} numbers, more than time, qpos, "
                                  f"qvel and act (delay history or plastic springs): not supported by the warp backend")
        self._columns = {"time": slice(0, 1), "qpos": self.layout.qpos, "qvel": self.layout.qvel,
                         "act": slice(self.layout.qvel.stop, self.layout.qvel.stop + base.na)}

    def _world_fields(self, variants: Sequence[mujoco.MjModel]) -> tuple[str, ...]:
        """The batchable fields that get a world dimension: the variants' differing ones and ``DR_FIELDS``."""
        names = batchable_fields(self.mjw)
        base = variants[0]
        arrays = [n for n in dir(base) if not n.startswith("_") and isinstance(getattr(base, n), np.ndarray)]
        differ = differing_fields(variants, arrays)
        for name in differ:
            if name not in names:
                raise WarpUnsupported(f"the variants differ in {name}, which MuJoCo Warp does not batch per world")
        return tuple(dict.fromkeys([*differ, *[n for n in DR_FIELDS if n in names and hasattr(base, n)]]))

    def _put_model(self, base: mujoco.MjModel) -> Any:
        """Variant 0 on the device, the per-world fields sized ``num_envs``; box-box contacts as MuJoCo's."""
        try:
            model = self.mjw.put_model(base, batch_sizes={n: self.num_envs for n in self.fields})
        except NotImplementedError as e:
            raise WarpUnsupported(f"MuJoCo Warp does not support this model: {e}") from e
        model.opt.disableflags |= int(self.mjw.DisableBit.NATIVECCD)  # primitive box-box (module docstring)
        model.opt.warn_overflow = 0  # capacity overflows are raised on the host (``_check_overflow``), not printed
        bits = [int(getattr(self.mjw.OverflowType, b)) for b in _CAPACITY_BITS if hasattr(self.mjw.OverflowType, b)]
        self._capacity_mask = int(np.bitwise_or.reduce(bits))
        for name in self.fields:
            self._check_field_layout(model, base, name)
        return model

    @staticmethod
    def _check_field_layout(model: Any, base: mujoco.MjModel, name: str) -> None:
        """The per-world array holds the MjModel field as it is (same numbers, same order): what is uploaded."""
        device = getattr(model, name).numpy()[0].astype(np.float64).reshape(-1)
        host = np.asarray(getattr(base, name), dtype=np.float64).reshape(-1)
        if device.shape != host.shape or not np.allclose(device, host, rtol=1e-6, atol=1e-6):
            raise WarpUnsupported(f"MuJoCo Warp stores {name} differently from MuJoCo; it cannot be set per world here")

    def _allocate_io(self) -> None:
        """Device buffers of every substep's controls and results, and their host mirrors."""
        wp, d, n, s = self.wp, self.data, self.num_envs, self.nstep
        self._ctrl_in = wp.zeros((s, n, d.ctrl.shape[1]), dtype=float)
        out = {name: wp.zeros((s, *getattr(d, name).shape), dtype=float)
               for name in ("time", "qpos", "qvel", "act", "sensordata")}
        self._out = {k: v for k, v in out.items() if v.size}  # no actuator state or no sensors: nothing to copy
        self._state_in = {k: getattr(d, k) for k in ("time", "qpos", "qvel", "act") if getattr(d, k).size}
        arrays = (self._ctrl_in, *self._out.values(), *self._state_in.values())
        self._host = {id(a): self._host_mirror(a) for a in arrays}

    def _host_mirror(self, array: Any) -> Any:
        """The array itself on the CPU device; a pinned host array of its shape on CUDA."""
        if self.device.is_cpu:
            return array
        return self.wp.empty(array.shape, dtype=array.dtype, device="cpu", pinned=True)

    # --- the protocol -----------------------------------------------------------------------
    def set_variants(self, env_ids: np.ndarray, variant_ids: np.ndarray) -> None:
        self.variant_of_env[env_ids] = variant_ids
        self._assigned = False

    def step(self, state: np.ndarray, control: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with self.wp.ScopedDevice(self.device):
            self._sync_model()
            for name, array in self._state_in.items():
                self._upload(array, state[:, self._columns[name]])
            self._upload(self._ctrl_in, control.transpose(1, 0, 2))
            self.data.overflow.zero_()
            self._launch()
            self._download()
        self._check_overflow()
        return self._state_host, self._sens_host

    def close(self) -> None:
        self._graph = None

    # --- stepping ---------------------------------------------------------------------------
    def _upload(self, array: Any, values: np.ndarray) -> None:
        """Host values into a device array through its mirror (ordered before the next launch)."""
        mirror = self._host[id(array)]
        mirror.numpy()[...] = values.reshape(mirror.shape)
        if mirror is not array:
            self.wp.copy(array, mirror)

    def _download(self) -> None:
        """Every substep's state and sensors into the host arrays, (N, nstep, ...) as rollout returns them."""
        if not self.device.is_cpu:
            for array in self._out.values():
                self.wp.copy(self._host[id(array)], array)
            self.wp.synchronize_device(self.device)
        for name, array in self._out.items():
            out = self._host[id(array)].numpy()
            out = out.transpose(1, 0, *range(2, out.ndim)).reshape(self.num_envs, self.nstep, -1)
            if name == "sensordata":
                self._sens_host[:] = out
            else:
                self._state_host[:, :, self._columns[name]] = out

    def _substeps(self) -> None:
        """One policy step on the device: per substep ctrl -> step -> time, qpos, qvel, act and sensors out."""
        wp, mjw, m, d = self.wp, self.mjw, self.model, self.data
        d.qacc_warmstart.zero_()  # as mujoco.rollout without an initial warm start
        for s in range(self.nstep):
            wp.copy(d.ctrl, self._ctrl_in[s])
            mjw.step(m, d)
            for name, buffer in self._out.items():
                wp.copy(buffer[s], getattr(d, name))

    def _launch(self) -> None:
        if not self._use_graph:
            self._substeps()
            return
        if self._graph is None:
            self._substeps()  # compiles and loads every kernel first: a graph capture cannot
            with self.wp.ScopedCapture(device=self.device) as capture:
                self._substeps()
            self._graph = capture.graph
        self.wp.capture_launch(self._graph)

    def _check_overflow(self) -> None:
        flags = self.data.overflow.numpy().astype(np.int64)
        self.last_overflow = flags
        bad = np.nonzero(flags & self._capacity_mask)[0]
        if len(bad) == 0:
            return
        kinds = [b for b in _CAPACITY_BITS if hasattr(self.mjw.OverflowType, b)
                 and int(flags[bad[0]]) & int(getattr(self.mjw.OverflowType, b))]
        raise WarpCapacityError(f"{len(bad)} of {self.num_envs} worlds overflowed ({', '.join(kinds)} in env "
                                f"{bad[0]}): raise the warp backend's nconmax (now {self.nconmax}) or njmax (now "
                                f"{self.njmax})")

    # --- domain randomisation -----------------------------------------------------------------
    def _sync_model(self) -> None:
        """Upload the per-world fields when a variant's values or the env -> variant map changed."""
        changed = not self._assigned
        for name in self.fields:
            table = np.stack([np.asarray(getattr(v, name), dtype=np.float64) for v in self.variants])
            old = self._tables.get(name)
            if old is None or not np.array_equal(old, table):
                self._tables[name] = table
                changed = True
        if not changed:
            return
        for name in self.fields:
            target = getattr(self.model, name)
            values = self._tables[name][self.variant_of_env]
            target.assign(values.reshape(target.shape + values.shape[len(target.shape):]))
        self._assigned = True
