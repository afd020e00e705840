"""The native control loop: ``tick.c`` compiled at first use, loaded with ctypes.

:class:`NativeLoop` (:mod:`bytemini.native.loop`) is the compiled twin of
:class:`bytemini.loop.PythonLoop`, behind the same four methods that
:class:`bytemini.task.ShoeLacingSim` calls (the one place that picks either is
:meth:`~bytemini.task.ShoeLacingSim._loop`). Its ``advance`` runs the 100 Hz
controller ticks (:meth:`bytemini.controller.DiffIKController.apply_fast`), the
grasp fast path and the physics steps of a policy step in one call of
``bm_advance`` in ``tick.c``: a transliteration that calls the same MuJoCo
functions in the same order, with the same element-wise arithmetic, so
trajectories are bitwise the same as the Python path's (which stays the
reference implementation). Ticks that need the grasp logic (a gripper holding
something, or closed on something lace- or tab-thick) hand back to Python
(:meth:`bytemini.grasp.Grasps.update`) for that tick. ``post_step`` runs
``bm_post`` (bad-state check, lace keypoints, their speed and lowest height)
the same way, ``count_crossings`` ``bm_cross`` after the ring-plane sides
(numpy's matmul): the in-ring test, the tip pieces, the tunnelling check and
the end counts, the same values (an entry on a ring's rim to an ulp, where the
order of numpy's 3-term sum could decide, hands back to the numpy code), and
``observe`` ``bm_obs`` for the entries of the observation between its matmuls.
:class:`NativeTick` holds the ctypes arguments of one controller and ``MjData``.

The C source is compiled once per source / MuJoCo version / compiler / flags
into a cache directory (``$BYTEMINI_NATIVE_CACHE``, else
``$XDG_CACHE_HOME/bytemini`` or ``~/.cache/bytemini``), written under a temporary
name and renamed into place (processes compiling at the same time are safe),
and linked against the very ``libmujoco`` the Python bindings loaded.

``BYTEMINI_NATIVE``: unset or ``auto``: native when it builds, else the Python
path with one warning saying why; ``0``: the Python path; ``1``: native, an
error when it cannot be built. The compiler is ``$CC`` when set, else ``cc`` or
``gcc``.
"""
from __future__ import annotations

import ctypes
import glob
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings

import mujoco
import numpy as np

__all__ = ["NativeLoop", "NativeTick", "load", "mode", "status", "NativeUnavailable", "FLAGS"]

SOURCE = os.path.join(os.path.dirname(__file__), "tick.c")
#: compiler flags: no FMA contraction, no sin/cos builtins (a fused sincos
#: could round differently from the libm calls of the Python path)
FLAGS = ("-O2", "-std=c99", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math",
         "-fno-builtin-sin", "-fno-builtin-cos")

# flags of bm_advance (tick.c)
HOLDING, FIXED_TICK, NO_KINEMATICS, TAB_ON = 1, 2, 4, 8


class NativeUnavailable(RuntimeError):
    """The native tick could not be built or loaded (``BYTEMINI_NATIVE=1``)."""


_lib = None  # the loaded library, False once it failed
_reason = ""  # why it is not used
_warned = False


def mode() -> str:
    """``BYTEMINI_NATIVE`` as ``"auto"``, ``"0"`` or ``"1"``."""
    v = os.environ.get("BYTEMINI_NATIVE", "auto").strip().lower() or "auto"
    if v not in ("auto", "0", "1"):
        raise ValueError(f"BYTEMINI_NATIVE must be unset, 'auto', '0' or '1', got {v!r}.")
    return v


def cache_dir() -> str:
    d = os.environ.get("BYTEMINI_NATIVE_CACHE")
    if d:
        return d
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "bytemini")


def find_compiler() -> str | None:
    """``$CC``, else ``cc``, else ``gcc`` (a path), or ``None``."""
    for c in (os.environ.get("CC"), "cc", "gcc"):
        if c:
            p = shutil.which(c)
            if p:
                return p
    return None


def _mujoco_lib() -> str:
    d = os.path.dirname(mujoco.__file__)
    exact = os.path.join(d, f"libmujoco.so.{mujoco.__version__}")
    if os.path.exists(exact):
        return exact
    libs = sorted(glob.glob(os.path.join(d, "libmujoco.so*")))
    if not libs:
        raise NativeUnavailable(f"no libmujoco.so* next to the mujoco bindings in {d}")
    return libs[0]


def build(cache: str | None = None, source: str = SOURCE) -> str:
    """Compile ``source`` (``tick.c``) into the cache (if not there yet) and return the library path."""
    cc = find_compiler()
    if cc is None:
        raise NativeUnavailable("no C compiler found ($CC, cc, gcc)")
    lib = _mujoco_lib()
    inc = os.path.join(os.path.dirname(mujoco.__file__), "include")
    with open(source, "rb") as f:
        src = f.read()
    h = hashlib.sha256()
    for part in (src, mujoco.__version__.encode(), lib.encode(), cc.encode(), " ".join(FLAGS).encode()):
        h.update(part)
        h.update(b"\0")
    cache = cache or cache_dir()
    out = os.path.join(cache, f"tick-{h.hexdigest()[:16]}.so")
    if os.path.exists(out):
        return out
    try:
        os.makedirs(cache, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=cache, prefix=".tick-", suffix=".so.tmp")
        os.close(fd)
    except OSError as e:
        raise NativeUnavailable(f"cannot write the cache directory {cache!r}: {e}") from e
    libdir = os.path.dirname(lib)
    cmd = [cc, *FLAGS, "-I", inc, source, "-o", tmp, lib, f"-Wl,-rpath,{libdir}", "-lm"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise NativeUnavailable(f"compiling {source} failed ({' '.join(cmd)}):\n{r.stderr.strip()}")
        os.replace(tmp, out)  # atomic: a reader sees the old name absent or the whole file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def _load_lib(path: str):
    lib = ctypes.CDLL(path)
    vp, ci, po = ctypes.c_void_p, ctypes.c_int, ctypes.py_object
    lib.bm_advance.argtypes = [vp, vp, vp, vp, vp, ci, ci, ci]
    lib.bm_advance.restype = ci
    lib.bm_post.argtypes = [vp, vp, vp, vp, po, po, vp, po]
    lib.bm_post.restype = ci
    lib.bm_cross.argtypes = [po, po, ci, ci, ci, ctypes.c_double, po, po, po, vp]
    lib.bm_cross.restype = ci
    lib.bm_obs.argtypes = [vp, vp, ctypes.c_double, po, po, ci, ci, po, po, po]
    lib.bm_obs.restype = None
    lib.bm_layout.argtypes = [ci]
    lib.bm_layout.restype = ci
    if (lib.bm_layout(0), lib.bm_layout(1)) != (_CI_N, _CF_N):
        raise NativeUnavailable(f"{path}: argument layout {lib.bm_layout(0), lib.bm_layout(1)} != {(_CI_N, _CF_N)}")
    # arrays go to bm_post / bm_cross / bm_obs as objects: tick.c reads their
    # data pointer from numpy's array struct (checked here)
    lib.bm_array_data.argtypes = [po]
    lib.bm_array_data.restype = vp
    for a in (np.zeros(3), np.zeros((2, 5), dtype=np.float32)[1], np.empty(0)):
        if lib.bm_array_data(a) != a.ctypes.data:
            raise NativeUnavailable("numpy's array struct is not the one tick.c expects (data pointer)")
    return lib


def load():
    """The native library, or ``None`` for the Python path (see the module doc)."""
    global _lib, _reason, _warned
    md = mode()
    if md == "0":
        return None
    if _lib is None:
        try:
            _lib = _load_lib(build())
            _reason = ""
        except (NativeUnavailable, OSError) as e:
            _lib, _reason = False, str(e)
    if _lib is False:
        if md == "1":
            raise NativeUnavailable(f"BYTEMINI_NATIVE=1 but the native tick is unavailable: {_reason}")
        if not _warned:
            _warned = True
            warnings.warn(
                f"bytemini: native control tick unavailable ({_reason}); using the Python path "
                "(same trajectories, slower). Set BYTEMINI_NATIVE=0 to silence this.",
                RuntimeWarning,
                stacklevel=2,
            )
        return None
    return _lib


def status() -> str:
    """``"native"`` or ``"python"``: the path :func:`load` picks now."""
    try:
        return "native" if load() is not None else "python"
    except NativeUnavailable:
        return "python"


def _reset_for_tests() -> None:
    """Forget the loaded library and the warning (tests only)."""
    global _lib, _reason, _warned
    _lib, _reason, _warned = None, "", False


# layout of the ci / cf arguments (tick.c's CI_* / CF_*)
_CI_N, _CF_N = 19, 87
_CF_GH, _CF_LO, _CF_HI, _CF_DAMP = 9, 23, 37, 51


class NativeTick:
    """The arguments of ``bm_advance`` for one controller and one ``MjData``.

    Args:
        lib: :func:`load`'s library.
        ctrl (DiffIKController): its model addresses and parameters are copied
            (:meth:`matches` tells whether they still hold).
        data (mujoco.MjData): the data the calls step.
        grasp_windows: ``(lace_lo, lace_hi, tab_lo, tab_hi)``, the jaw gaps
            (open intervals) at which :meth:`bytemini.grasp.Grasps.update` acts.
        finger_q0, finger_d0: the qpos / dof address of each gripper's first
            finger joint (the second follows it).
        ticks, substeps: controller ticks per policy step (schedule rows),
            physics steps per tick.
        post: ``(cp, ring_sign)`` of :meth:`post` (int and float64 arrays,
            see ``bm_post`` in tick.c).
    """

    def __init__(self, lib, ctrl, data, grasp_windows, finger_q0, finger_d0, ticks: int, substeps: int, post):
        self.lib = lib
        self.ctrl, self.data = ctrl, data
        self.key = self._key(ctrl)
        m = ctrl.model
        ci = np.zeros(_CI_N, dtype=np.intc)
        ci[:] = [
            m.nv, ctrl.site[0], ctrl.site[1], ctrl._q0[0], ctrl._q0[1], ctrl._d0[0], ctrl._d0[1], ctrl._bq0,
            ctrl.act[0, 0], ctrl.act[1, 0], ctrl.finger_act[0, 0], ctrl.finger_act[1, 0], ctrl.base_act[0],
            finger_q0[0], finger_q0[1], ticks, substeps, finger_d0[0], finger_d0[1],
        ]
        cf = np.zeros(_CF_N)
        cf[0:9] = [ctrl._inv_w, ctrl.rotation_weight, -ctrl.nullspace_gain, ctrl.max_joint_step, ctrl.finger_travel,
                   *grasp_windows]
        cf[_CF_GH:_CF_LO] = ctrl._gain_home.reshape(-1)
        cf[_CF_LO:_CF_HI] = ctrl.lo.reshape(-1)
        cf[_CF_HI:_CF_DAMP] = ctrl.hi.reshape(-1)
        cf[_CF_DAMP:] = ctrl._damp_eye6.reshape(-1)
        self.ci, self.cf = ci, cf
        self.io = np.zeros(24 * ticks + 5)
        self.io_pos = self.io[: 6 * ticks].reshape(ticks, 2, 3)
        self.io_R = self.io[6 * ticks : 24 * ticks].reshape(ticks, 2, 3, 3)
        self.io_grip = self.io[24 * ticks : 24 * ticks + 2]
        self.io_base = self.io[24 * ticks + 2 :]
        self._args = (m._address, data._address, ci.ctypes.data, cf.ctypes.data, self.io.ctypes.data)
        self._fn = lib.bm_advance
        cp, ring_sign = post
        self.post_cp = np.ascontiguousarray(cp, dtype=np.intc)
        self.post_ring_sign = np.ascontiguousarray(ring_sign, dtype=float)
        nk, ne2 = int(cp[0]), int(cp[1])
        self.post_rows = nk + ne2 + 1
        self.post_size = 3 * (self.post_rows + ne2)
        self.rel_shape = (ne2, nk, 3)
        self.post_out = np.empty(2)
        self._post_args = (m._address, data._address, self.post_cp.ctypes.data, self.post_ring_sign.ctypes.data)
        self._post_out_p = self.post_out.ctypes.data
        self._post_fn = lib.bm_post
        self._cross_fn = lib.bm_cross
        self._obs_fn = lib.bm_obs
        self._obs_args = None  # (d, oi pointer, jaw divisor) once obs_layout is set
        self.cross_lower = np.empty(2, dtype=np.intc)
        self._cross_lower_p = self.cross_lower.ctypes.data

    @staticmethod
    def _key(ctrl):
        """What the copied parameters depend on (compared per call, cheap)."""
        return (ctrl.model, ctrl._gain_home, ctrl._inv_w, ctrl.rotation_weight, ctrl.nullspace_gain,
                ctrl.max_joint_step, ctrl.finger_travel, ctrl._damp_eye6, ctrl.lo, ctrl.hi)

    def matches(self, ctrl, data) -> bool:
        """Are ``ctrl``'s parameters and ``data`` still the ones copied?"""
        if data is not self.data or ctrl is not self.ctrl:
            return False
        try:  # the same objects (the common case) compare equal without __eq__
            return self._key(ctrl) == self.key
        except ValueError:  # an array was replaced: its == is element-wise
            return False

    def load_schedule(self, sched_pos, sched_R, grip, base_vel) -> None:
        np.copyto(self.io_pos, sched_pos)
        np.copyto(self.io_R, sched_R)
        np.copyto(self.io_grip, grip)
        np.copyto(self.io_base, base_vel)

    def post(self, buf: np.ndarray, prev_kp: np.ndarray, rel: np.ndarray) -> int:
        """``bm_post`` (see tick.c) into ``buf`` (C-contiguous float64 ``[post_size]``)
        and ``rel`` (``[ne2, nk, 3]``, likewise) against ``prev_kp`` (C-contiguous
        float64 ``[nk, 3]``); 1 for a bad state."""
        mp, dp, cpp, rsp = self._post_args
        return self._post_fn(mp, dp, cpp, rsp, buf, prev_kp, self._post_out_p, rel)

    def cross(self, rel: np.ndarray, s: np.ndarray, ne: int, radius: float, prev_total: np.ndarray,
              prev_tip: np.ndarray, out: np.ndarray) -> int:
        """``bm_cross`` (see tick.c): ``rel`` ``[R, P + 1, 3]``, ``s`` ``[R, P + 1(, 1)]``,
        ``prev_total`` / ``prev_tip`` ``[R]`` and ``out`` (``[R * P + 4 * R]``), all
        C-contiguous float64; the lower pieces go to :attr:`cross_lower`. Returns
        1 for tunnelling, 0, or -1 (an entry for the numpy code)."""
        R, P1 = rel.shape[0], rel.shape[1]
        return self._cross_fn(rel, s, R, P1, ne, radius, prev_total, prev_tip, out, self._cross_lower_p)

    def obs_layout(self, arm_q0, arm_d0, finger_q0, i_shoe_rv: int, nb: int, ne2: int, jaw_div: float) -> None:
        """The fixed arguments of :meth:`obs` (see ``bm_obs`` in tick.c)."""
        self.obs_oi = np.array([*arm_q0, *arm_d0, *finger_q0, i_shoe_rv, nb, ne2], dtype=np.intc)
        self._obs_args = (self.data._address, self.obs_oi.ctypes.data, float(jaw_div))

    def obs(self, Rp: np.ndarray, Rs: np.ndarray, h0: int, h1: int, ec: np.ndarray, st: np.ndarray,
            pr: np.ndarray) -> None:
        """``bm_obs`` (see tick.c): ``Rp`` ``[2, 3, 3]``, ``Rs`` ``[3, 3]``, ``ec`` ``[2, ne2]``
        (C-contiguous float64), ``st``, ``pr`` (C-contiguous float32) written."""
        dp, oip, jd = self._obs_args
        self._obs_fn(dp, oip, jd, Rp, Rs, h0, h1, ec, st, pr)

    def advance(self, tick: int, n: int, flags: int) -> int:
        """``bm_advance`` (see tick.c): the number of ticks completed."""
        mp, dp, cip, cfp, iop = self._args
        return self._fn(mp, dp, cip, cfp, iop, tick, n, flags)


from .loop import NativeLoop  # noqa: E402 (it builds on the names above)
