"""TorchRL (and gymnasium) front-ends of the ByteMini-v2 shoe-lacing task.

Episode data format (what ``env.rollout(T)`` and the scripted teleoperator
return; TorchRL's TED layout, canonical VLA keys), a TensorDict of batch
``[T]``:

====================================== ===========================================
key                                    content
====================================== ===========================================
``("observation", "state")``           float32 ``[T, 48]`` proprioception
``("observation", "privileged")``      float32 ``[T, P]`` lace keypoints, eyelets,
                                       shoe pose, grasps, counts, target, stages
``("observation", "image", cam)``      uint8 ``[T, 3, H, W]``, cam in ``head``,
                                       ``left_wrist``, ``right_wrist`` (pixel mode)
``"language_instruction"``             str (NonTensorData), one per episode
``"stage_flags"``                      bool ``[T, 5]``, names in
                                       :attr:`ShoeLacingEnv.stage_names`
``"failure_code"``                     int64 ``[T, 1]``, table in
                                       :data:`bytemini.task.FAILURE_CODES`
``"action"``                           float32 ``[T, 17]`` (layout: :mod:`bytemini.task`)
``("next", ...)``                      the observation keys after the step, and
``("next", "reward")``                 float32 ``[T, 1]`` (1 on success -- threaded,
                                       pulled tight, at rest, let go -- else 0)
``("next", "done" / "terminated" /     bool ``[T, 1]``
"truncated")``
====================================== ===========================================

Teleoperated episodes (:mod:`bytemini.teleop`) add ``"suboptimal_label"``
bool ``[T, 1]`` (the ground-truth column of ``torchrl_grrl.data.dataset``),
``"failed_attempt_label"`` bool ``[T, 1]`` (the steps of failed attempts,
each from its start to its retry keyframe) and ``"suboptimal_reason"`` int64
``[T, 1]`` (code table :data:`bytemini.teleop.LABEL_CODES`), always end with
``("next", "done")`` (an operator who stops early truncates), and come with a
metadata dict (``success``, ``retry_keyframes``: step indices where a retry
starts, ``failed_attempts``: ``(start, keyframe, code)`` of each failed
attempt, ``layout``, ``instruction``, ``seed``, ``stage_reached``, ``failure``).
On-disk storage is the library's ``torchrl_grrl.data.dataset`` business.

Timing: one env step is one 25 Hz policy step = 4 controller ticks (100 Hz)
= 20 physics steps (500 Hz). In state-only mode (``pixels=False``) nothing is
rendered; in pixel mode every camera is rendered once per step with the fast
settings of the root model (no multisampling, shadows, reflections, skybox).
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from tensordict.base import _is_tensor_collection
from torchrl.data import Binary, Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from .task import FAILURE_CODES, STAGE_NAMES, ShoeLacingSim, TaskConfig

__all__ = ["ShoeLacingEnv", "ShoeLacingGymEnv", "CAMERAS", "register_gymnasium", "make_env"]

CAMERAS = ("head", "left_wrist", "right_wrist")
_NO_BATCH = torch.Size([])


def _place(tree: dict, src: TensorDict, dst: TensorDict) -> bool:
    """Set ``src``'s entries named by ``tree`` (nested key dict) into ``dst``.

    ``_StepMDP._grab_and_place`` for plain TensorDicts: sub-dicts are filled
    into ``dst``'s own (already copied) sub-TensorDict or a new empty one,
    tensor collections (non-tensor data included) are copied, tensors are
    shared. Returns False, having possibly written part of ``dst``, when an
    entry is missing or not a plain TensorDict where one is needed.
    """
    entries = src._tensordict
    for key, sub in tree.items():
        val = entries.get(key)
        if val is None:
            return False
        if sub is not None:
            if type(val) is not TensorDict:
                return False
            out = dst._tensordict.get(key)
            if out is None or out.batch_size != val.batch_size:
                out = val.empty(batch_size=val.batch_size)
            elif type(out) is not TensorDict:
                return False
            if not _place(sub, val, out):
                return False
            val = out
        elif _is_tensor_collection(type(val)):
            val = val.copy()
        dst._set_str(key, val, validated=True, inplace=False, non_blocking=False)
    return True


class _LeanStepMDP:
    """TorchRL's ``_StepMDP`` (``keep_other=True``) for plain TensorDicts.

    The same result, built from the generic object's own key trees: every root
    entry but the excluded ones (``"next"``, reward, done flags, ``"_reset"``),
    containers copied and tensors shared, then the observation and done entries
    of ``"next"`` placed on top. The generic version checks the type of every
    entry for lazy stacks and non-tensor data, which costs about as much as the
    rest of a TorchRL step here; any input it handles differently (lazy stacks,
    missing entries, other TensorDict types) is passed on to it.
    """

    def __init__(self, generic):
        self.generic = generic
        self.drop = frozenset(generic.exclude_from_root)
        self.tree = generic.keys_from_next
        # root entries that the placement from "next" replaces whole (a leaf
        # there): not copied, only set to hold their place in the key order
        self.replaced = frozenset(k for k, v in self.tree.items() if v is None)
        # a nested exclusion (or keep_other=False) needs the generic tree walk
        self.enabled = generic.keep_other and all(v is None for v in generic.exclude_from_root.values())

    def __call__(self, tensordict):
        nxt = tensordict._tensordict.get("next") if type(tensordict) is TensorDict else None
        if not self.enabled or type(nxt) is not TensorDict:
            return self.generic(tensordict)
        out = tensordict.empty()
        drop, replaced, dst = self.drop, self.replaced, out._tensordict
        for key, val in tensordict._tensordict.items():
            if key in drop:
                continue
            if key in replaced:
                dst[key] = val  # a placeholder: _place sets the entry from "next" (or fails)
            else:
                if _is_tensor_collection(type(val)):
                    val = val.copy()
                out._set_str(key, val, validated=True, inplace=False, non_blocking=False)
        if not _place(self.tree, nxt, out):
            return self.generic(tensordict)
        return out


class _CameraRenderer:
    """Renders the named cameras of one model with the fast settings."""

    def __init__(self, model, height: int, width: int):
        import mujoco

        self._mujoco = mujoco
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        flags = self.renderer.scene.flags
        for f in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
            flags[f] = 0
        self.option = mujoco.MjvOption()

    def render(self, data, camera: str) -> np.ndarray:
        self.renderer.update_scene(data, camera=camera, scene_option=self.option)
        return self.renderer.render()

    def close(self):
        self.renderer.close()


class ShoeLacingEnv(EnvBase):
    """The ByteMini-v2 shoe-lacing task as a TorchRL environment.

    Keyword Args:
        config (TaskConfig, optional): task settings (difficulty, eyelets, ...).
        pixels (bool): render the cameras into ``("observation", "image", cam)``;
            ``False`` (state-only) renders nothing. Default ``False``.
        cameras (sequence of str): cameras to render in pixel mode.
        image_size (int or (int, int)): ``(H, W)`` of every camera image.
        seed (int, optional): seed of the episode randomisation.
        device: TorchRL device (the simulation runs on the CPU).
        action_bounds (str): ``"clip"`` (default; out-of-bound actions are
            clipped to the action spec) or ``"error"`` (they raise).

    Examples:
        >>> from bytemini.torchrl_env import ShoeLacingEnv
        >>> env = ShoeLacingEnv(seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "observation", "state"].shape
        torch.Size([3, 48])
        >>> td["language_instruction"][0].startswith("thread the")
        True
    """

    stage_names = STAGE_NAMES
    failure_codes = FAILURE_CODES

    def __init__(
        self,
        *,
        config: TaskConfig | None = None,
        pixels: bool = False,
        cameras: Sequence[str] = CAMERAS,
        image_size: int | Sequence[int] = 64,
        seed: int | None = None,
        device="cpu",
        action_bounds: str = "clip",
    ):
        super().__init__(device=device, batch_size=torch.Size([]))
        if action_bounds not in ("clip", "error"):
            raise ValueError(f"ShoeLacingEnv: action_bounds must be 'clip' or 'error', got {action_bounds!r}.")
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"ShoeLacingEnv: unknown cameras {unknown}; available: {CAMERAS}.")
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = tuple(int(s) for s in image_size)
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise ValueError(f"ShoeLacingEnv: image_size must be (H, W) with H, W >= 8, got {image_size}.")
        self.pixels = bool(pixels)
        self.cameras = tuple(cameras)
        self.action_bounds = action_bounds
        self.sim = ShoeLacingSim(config=config, seed=seed)
        # the simulation writes CPU tensors; on another device _pack leaves the
        # device unset and TorchRL moves the output (no fast path there)
        self._td_device = self.device if self.device is not None and self.device.type == "cpu" else None
        self._renderers: dict = {}
        self._make_specs()

    # -- specs -------------------------------------------------------------------
    def _make_specs(self) -> None:
        sim, dev = self.sim, self.device
        obs = Composite(
            state=Unbounded(shape=(sim.state_dim,), dtype=torch.float32, device=dev),
            privileged=Unbounded(shape=(sim.privileged_dim,), dtype=torch.float32, device=dev),
            shape=(),
            device=dev,
        )
        if self.pixels:
            H, W = self.image_size
            obs["image"] = Composite(
                {c: Bounded(0, 255, shape=(3, H, W), dtype=torch.uint8, device=dev) for c in self.cameras},
                shape=(),
                device=dev,
            )
        self.observation_spec = Composite(
            observation=obs,
            language_instruction=NonTensor(shape=(), example_data=sim.instruction_text("left", 2), device=dev),
            stage_flags=Binary(n=len(STAGE_NAMES), shape=(len(STAGE_NAMES),), dtype=torch.bool, device=dev),
            failure_code=Bounded(0, max(FAILURE_CODES), shape=(1,), dtype=torch.int64, device=dev),
            shape=(),
            device=dev,
        )
        self.action_spec = Bounded(
            low=torch.as_tensor(sim.action_low, dtype=torch.float32),
            high=torch.as_tensor(sim.action_high, dtype=torch.float32),
            shape=(sim.action_dim,),
            dtype=torch.float32,
            device=dev,
        )
        self.reward_spec = Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=dev),
            shape=(),
            device=dev,
        )

    # -- core --------------------------------------------------------------------
    def _images(self) -> dict:
        key = (self.sim.layout["size_index"],)
        r = self._renderers.get(key)
        if r is None:
            if "MUJOCO_GL" not in os.environ:
                os.environ["MUJOCO_GL"] = "egl"
            r = self._renderers[key] = _CameraRenderer(self.sim.model, *self.image_size)
        out = {}
        for c in self.cameras:
            img = r.render(self.sim.data, c)
            out[c] = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)
        return out

    def _pack(self, obs: dict, step: tuple | None = None) -> TensorDict:
        # Built once per step with the unchecked constructors: every entry is a
        # fresh CPU tensor of the spec's shape and dtype, batch size (), and the
        # env's device is set up front, so that EnvBase.step does not re-cast
        # the whole output when it stores it under "next". ``step``: (reward,
        # terminated, truncated) of a step, added as its [1]-shaped entries.
        dev = self._td_device
        o = {
            "state": torch.from_numpy(obs["state"]),
            "privileged": torch.from_numpy(obs["privileged"]),
        }
        if self.pixels:
            o["image"] = TensorDict._new_unsafe(self._images(), batch_size=_NO_BATCH, device=dev)
        entries = {
            "observation": TensorDict._new_unsafe(o, batch_size=_NO_BATCH, device=dev),
            "language_instruction": NonTensorData(self.sim.instruction, batch_size=_NO_BATCH, device=dev),
            "stage_flags": torch.from_numpy(obs["stage_flags"]),
            "failure_code": torch.from_numpy(np.array([self.sim.failure], dtype=np.int64)),
        }
        if step is not None:
            reward, terminated, truncated = step
            entries["reward"] = torch.from_numpy(np.array([reward], dtype=np.float32))
            entries["terminated"] = torch.from_numpy(np.array([terminated]))
            entries["truncated"] = torch.from_numpy(np.array([truncated]))
            entries["done"] = torch.from_numpy(np.array([terminated or truncated]))
        return TensorDict._new_unsafe(entries, batch_size=_NO_BATCH, device=dev)

    def _reset(self, tensordict: TensorDictBase | None = None, *, options: dict | None = None, **kwargs) -> TensorDictBase:
        # env.reset(options={...}) fixes layout fields (ShoeLacingSim.reset)
        out = self._pack(self.sim.reset(options=options))
        out["done"] = torch.zeros(1, dtype=torch.bool)
        out["terminated"] = torch.zeros(1, dtype=torch.bool)
        out["truncated"] = torch.zeros(1, dtype=torch.bool)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action", None)
        if action is None:
            raise KeyError("ShoeLacingEnv.step: the input TensorDict has no 'action' entry.")
        if action.shape != (self.sim.action_dim,):
            raise ValueError(
                f"ShoeLacingEnv.step: 'action' must have shape ({self.sim.action_dim},), got {tuple(action.shape)}."
            )
        # float32 -> float64 is exact: the same values as a torch-side cast
        a = action.detach().cpu().numpy().astype(np.float64)
        if self.action_bounds == "error":
            if not np.isfinite(a).all():
                raise ValueError(
                    f"ShoeLacingEnv.step: 'action' has non-finite entries at {np.nonzero(~np.isfinite(a))[0].tolist()}."
                )
            bad = np.nonzero((a < self.sim.action_low - 1e-6) | (a > self.sim.action_high + 1e-6))[0]
            if len(bad):
                raise ValueError(f"ShoeLacingEnv.step: 'action' entries {bad.tolist()} are outside the action spec.")
        # ShoeLacingSim.step refuses non-finite entries and clips to the bounds
        obs, reward, terminated, truncated = self.sim.step(a)
        return self._pack(obs, (reward, terminated, truncated))

    # -- TorchRL step plumbing ------------------------------------------------------
    # Two of EnvBase's private hooks are overridden, where a benchmark showed
    # that it pays (benchmarks/bench_env.py --plumbing, and per call: the lean
    # step_mdp ~30 us against ~95 us, _step_proc_data ~0.5 us against ~33 us,
    # of a ~4 ms step); the overrides of step and _step_and_maybe_reset saved
    # ~10 and ~7 us and were dropped (EnvBase's own run). TorchRL has no public
    # API for either. tests/envs/test_torchrl_fast_paths.py checks that both
    # give what EnvBase gives, and that the private TorchRL / TensorDict names
    # they use still do what they assume.
    def _step_proc_data(self, next_tensordict_out):
        # _step writes the reward ([1]) and all three done flags ([1]) itself:
        # EnvBase's reshaping and completion of missing done keys would be no-ops
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    @property
    def _step_mdp(self):
        # what step_and_maybe_reset, rollout and the collectors call per step;
        # rebuilt with EnvBase's cached generic one (specs changed -> new trees)
        generic = super()._step_mdp
        lean = self.__dict__.get("_lean_step_mdp")
        if lean is None or lean.generic is not generic:
            lean = self.__dict__["_lean_step_mdp"] = _LeanStepMDP(generic)
        return lean

    def _set_seed(self, seed: int | None) -> None:
        self.sim.seed(seed)

    def close(self, *, raise_if_closed: bool = True):
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
        super().close(raise_if_closed=raise_if_closed)


def make_env(**kwargs) -> ShoeLacingEnv:
    """Picklable constructor for ``SerialEnv`` / ``ParallelEnv`` / collectors."""
    return ShoeLacingEnv(**kwargs)


class ShoeLacingGymEnv:
    """gymnasium front-end (state-only): Dict observations ``state`` / ``privileged``.

    Registered as ``"ByteMini/ShoeLacing-v0"`` by :func:`register_gymnasium`.
    ``info`` carries the instruction, stage flags and failure code.
    """

    metadata = {"render_modes": []}

    def __new__(cls, *args, **kwargs):
        import gymnasium as gym

        class _Env(gym.Env):
            metadata = {"render_modes": []}

            def __init__(self, config: TaskConfig | None = None, **_):
                super().__init__()
                self.sim = ShoeLacingSim(config=config)
                self.action_space = gym.spaces.Box(
                    self.sim.action_low.astype(np.float32), self.sim.action_high.astype(np.float32), dtype=np.float32
                )
                self.observation_space = gym.spaces.Dict(
                    state=gym.spaces.Box(-np.inf, np.inf, (self.sim.state_dim,), np.float32),
                    privileged=gym.spaces.Box(-np.inf, np.inf, (self.sim.privileged_dim,), np.float32),
                )

            def _info(self, obs):
                return {
                    "language_instruction": self.sim.instruction,
                    "stage_flags": obs["stage_flags"],
                    "failure_code": self.sim.failure,
                }

            def reset(self, *, seed=None, options=None):
                super().reset(seed=seed)
                if seed is not None:
                    self.sim.seed(seed)
                obs = self.sim.reset(options=options)
                return {"state": obs["state"], "privileged": obs["privileged"]}, self._info(obs)

            def step(self, action):
                obs, r, term, trunc = self.sim.step(action)
                return {"state": obs["state"], "privileged": obs["privileged"]}, r, term, trunc, self._info(obs)

        return _Env(*args, **kwargs)


def register_gymnasium() -> None:
    """Register ``"ByteMini/ShoeLacing-v0"`` with gymnasium (idempotent)."""
    import gymnasium as gym

    if "ByteMini/ShoeLacing-v0" not in gym.registry:
        gym.register(id="ByteMini/ShoeLacing-v0", entry_point="bytemini.torchrl_env:ShoeLacingGymEnv")
