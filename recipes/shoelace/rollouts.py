"""Envs, executors and rollouts: the configured simulator, the chunk executors, episodes and their statistics.

The robot's facts (cameras, failure codes, stage names, the action layout's rotation-vector blocks,
the mirror map) come from :mod:`bytemini`.
"""
from __future__ import annotations

import json
import math
from functools import partial

import torch

from bytemini import ACTION_STATE_PAIRS, FAILURE_CODES, STAGE_NAMES

from recipes.shoelace.training import progress_bar
from torchrl_grrl.io import savefig_atomic

#: per-episode outcome columns: the robot's first four stage flags, then the task's success
STAGE_FLAG_NAMES = (*STAGE_NAMES[:4], "success")
#: the action's rotation-vector blocks (the trajectory optimiser interpolates them as rotations):
#: bytemini's pose pairs list each arm's pinch position, then its rotation vector
ROTATION_VECTORS = [[a for a, _ in ACTION_STATE_PAIRS[6 * arm + 3: 6 * arm + 6]] for arm in range(2)]


def task_config(cfg):
    from bytemini import TaskConfig
    from bytemini.scene import SceneGeometry

    t = cfg.task
    geometry = SceneGeometry(eyelet_radius=float(t.eyelet_radius), eyelet_pitch=float(t.eyelet_pitch))
    return TaskConfig(difficulty=float(t.difficulty), target_eyelets=tuple(t.target_eyelets),
                      target_ends=tuple(t.target_ends), max_steps=int(t.max_steps), geometry=geometry,
                      grasp_capture=float(t.grasp_capture))


def teleop_noise(cfg):
    from bytemini.teleop import TeleopNoise

    n = cfg.teleop
    return TeleopNoise(hesitation_prob=n.hesitation_prob, hesitation_steps=tuple(n.hesitation_steps),
                       speed_range=tuple(n.speed_range), jitter=n.jitter, miss_prob=n.miss_prob,
                       miss_offset=n.miss_offset, drop_prob=n.drop_prob, fail_prob=n.fail_prob,
                       dart_std=n.dart_std, dart_corr=n.dart_corr,
                       lineup_error=n.lineup_error, lineup_servo=bool(n.lineup_servo),
                       servo_gain=n.servo_gain, servo_tol=n.servo_tol,
                       miss_first_attempt=bool(n.get("miss_first_attempt", False)))


def env_kwargs(cfg) -> dict:
    kw = dict(config=task_config(cfg), pixels=bool(cfg.env.pixels))
    if cfg.env.pixels:
        kw.update(cameras=tuple(cfg.env.cameras), image_size=int(cfg.env.image_size))
    return kw


def _make_worker_env(threads: int, **kwargs):
    torch.set_num_threads(threads)
    from bytemini import make_env

    return make_env(**kwargs)


#: the previous step's action as an observation (NaN on the first step): what the robot was commanded
LAST_ACTION_KEY = ("observation", "last_action")


def last_action_transform():
    """TorchRL's ``LastAction`` writing :data:`LAST_ACTION_KEY` (NaN after a reset)."""
    from torchrl.envs.transforms import LastAction

    return LastAction(out_keys=[LAST_ACTION_KEY], default="nan")


def add_last_action(td):
    """The :data:`LAST_ACTION_KEY` columns an env with :func:`last_action_transform` would have written,
    for one recorded episode ``[T]`` (root: the previous action, NaN at ``t=0``; ``"next"``: the action)."""
    action = td.get("action")
    prev = torch.cat([torch.full_like(action[:1], float("nan")), action[:-1]])
    return td.set(LAST_ACTION_KEY, prev).set(("next", *LAST_ACTION_KEY), action.clone())


def robot_symmetry():
    """The robot's published mirror symmetry plus :data:`LAST_ACTION_KEY` (mirrored like the action)."""
    from bytemini.symmetry import make_symmetry

    from torchrl_grrl.data import Symmetry

    sym = make_symmetry()
    return Symmetry(vectors={**sym.vectors, LAST_ACTION_KEY: sym.vectors["action"]},
                    camera_pairs=sym.camera_pairs, word_pairs=sym.word_pairs)


def make_batched_env(cfg, workers: int, seed: int):
    """``workers`` simulator processes (``ParallelEnv``; ``SerialEnv`` for 1) with ``InitTracker`` and the
    last action in the observation."""
    from torchrl.envs import Compose, EnvCreator, InitTracker, ParallelEnv, SerialEnv, TransformedEnv

    fn = partial(_make_worker_env, 1, **env_kwargs(cfg))
    # use_buffers=False: the parent blocks on the workers' pipes instead of spin-polling shared memory
    # (TorchRL's default), which on a machine with no core to spare starves the simulators
    # (benchmarks/bench_batched_env.py)
    base = (ParallelEnv(workers, EnvCreator(fn), mp_start_method="spawn", use_buffers=False) if workers > 1
            else SerialEnv(1, fn))
    env = TransformedEnv(base, Compose(InitTracker(), last_action_transform()))
    env.set_seed(seed)
    return env


def make_seeded_env(env_kw: dict, seed: int):
    """One simulator with :func:`make_batched_env`'s transforms, seeded with ``seed``: what a remote
    collector worker of ``collector.backend=ray`` steps (one torch thread)."""
    from bytemini import make_env
    from torchrl.envs import Compose, InitTracker, TransformedEnv

    torch.set_num_threads(1)
    env = TransformedEnv(make_env(**env_kw), Compose(InitTracker(), last_action_transform()))
    env.set_seed(int(seed))
    return env


def env_facts(cfg) -> dict:
    """Sizes, bounds and instruction vocabulary of the configured env (one throw-away instance)."""
    from bytemini import make_env

    env = make_env(**env_kwargs(cfg))
    try:
        facts = dict(
            state_dim=env.sim.state_dim,
            privileged_dim=env.sim.privileged_dim,
            action_dim=env.sim.action_dim,
            low=env.action_spec.low.clone(),
            high=env.action_spec.high.clone(),
            cameras=tuple(cfg.env.cameras) if cfg.env.pixels else (),
            image_size=(int(cfg.env.image_size),) * 2,
            instructions=[env.sim.instruction_text(e, k) for e in cfg.task.target_ends for k in cfg.task.target_eyelets],
        )
    finally:
        env.close()
    return facts


def on_device(module, device):
    """``module`` run on ``device`` for CPU envs: inputs moved there, outputs moved back."""
    from tensordict.nn import TensorDictModuleBase

    device = torch.device(device)
    if device.type == "cpu":
        return module

    class OnDevice(TensorDictModuleBase):
        def __init__(self):
            super().__init__()
            self.module = module
            self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)

        def forward(self, td):
            present = [k for k in self.in_keys if k in td.keys(True)]
            out = self.module(td.select(*present).to(device))
            for k in self.out_keys:
                if k in out.keys(True):
                    td.set(k, out.get(k).to(td.device or "cpu"))
            return td

    return OnDevice()


def make_executor(cfg, policy, facts, kind: str | None = None):
    """Receding-horizon execution of the policy's chunks, or ACT-style temporal ensembling
    (``kind``, default ``executor.kind``), plus the trajectory optimiser when ``jerk_weight > 0``."""
    from torchrl_grrl.deploy import RecedingHorizonExecutor, TrajectoryOptimizer

    H, A = int(cfg.chunk_len), facts["action_dim"]
    optimizer = None
    if cfg.executor.jerk_weight > 0:
        optimizer = TrajectoryOptimizer(H, A, jerk_weight=float(cfg.executor.jerk_weight), low=facts["low"],
                                        high=facts["high"], rotation_vectors=ROTATION_VECTORS)
    if (kind or cfg.executor.kind) == "temporal_ensemble":
        from torchrl_grrl.deploy import TemporalEnsembleExecutor

        return TemporalEnsembleExecutor(on_device(policy, cfg.device), horizon=H, action_dim=A,
                                        decay=float(cfg.executor.ensemble_decay), optimizer=optimizer)
    return RecedingHorizonExecutor(on_device(policy, cfg.device), horizon=H, action_dim=A, execute_steps=int(cfg.executor.execute_steps),
                                   optimizer=optimizer)


def episode_records(rollout) -> list[dict]:
    """Per-env first-episode outcome of a ``[num_envs, T]`` rollout: stage flags, success, length, failure."""
    done = rollout["next", "done"].squeeze(-1)  # [N, T]
    out = []
    for i in range(done.shape[0]):
        idx = torch.nonzero(done[i]).flatten()
        end = int(idx[0]) if len(idx) else done.shape[1] - 1
        flags = rollout["next", "stage_flags"][i, end].tolist()
        success = bool(rollout["next", "reward"][i, : end + 1].sum() > 0)
        rec = {n: bool(f) for n, f in zip(STAGE_FLAG_NAMES[:4], flags[:4])}
        rec.update(success=success, length=end + 1, finished=bool(len(idx)),
                   failure=FAILURE_CODES.get(int(rollout["next", "failure_code"][i, end].item()), "?"))
        out.append(rec)
    return out


def worker_seeds(seed: int, workers: int) -> list[int]:
    """The seed each worker of a batched env gets from ``env.set_seed(seed)``.

    TorchRL seeds its workers in a chain: worker 0 gets ``seed``, worker ``i + 1`` the
    ``seed_generator`` of worker ``i``'s seed (``SerialEnv`` / ``ParallelEnv.set_seed``)."""
    from torchrl._utils import seed_generator

    out = [int(seed)]
    for _ in range(workers - 1):
        out.append(int(seed_generator(out[-1])))
    return out


def encode_actions(actions: torch.Tensor) -> dict:
    """``[T, A]`` actions as JSON: float32 bytes in base64 (exact, ~4/3 of the binary size)."""
    import base64

    a = actions.detach().cpu().to(torch.float32).contiguous().numpy()
    return {"shape": list(a.shape), "dtype": "float32", "b64": base64.b64encode(a.tobytes()).decode("ascii")}


def decode_actions(blob: dict) -> torch.Tensor:
    """The inverse of :func:`encode_actions`."""
    import base64

    import numpy as np

    if blob.get("dtype") != "float32":
        raise ValueError(f"decode_actions: expected float32 actions, got {blob.get('dtype')!r}.")
    a = np.frombuffer(base64.b64decode(blob["b64"]), dtype=np.float32).reshape(blob["shape"])
    return torch.from_numpy(a.copy())


#: per spawned evaluation process: its envs (by their kwargs) and the last executor it was sent
_EVAL_WORKER: dict = {}
#: the evaluation process pools, by size, kept between calls (a spawn costs seconds of imports)
_EVAL_POOLS: dict = {}


def situation_key(layout: dict) -> str:
    """What a state-only policy can tell apart in an episode's ``layout``: its fields but the shoe colour,
    floats to 0.1 mm / mrad, as one string. Two layouts with the same key start the same episode (at
    ``difficulty=0`` only the size, the lace end and the eyelet vary: a handful of keys), so a deterministic
    policy does the same on both and the paired test's layouts are not independent draws."""
    def rounded(v):
        if isinstance(v, float):
            return round(v, 4) + 0.0  # -0.0 (a zero jitter times a negative draw) is 0.0
        if isinstance(v, (list, tuple)):
            return [rounded(x) for x in v]
        return v

    return json.dumps({k: rounded(v) for k, v in sorted(layout.items()) if k != "colour_index"}, sort_keys=True)


def _episode_env(env_kw: dict):
    """One env with ``InitTracker`` and the last action in the observation (cached per kwargs)."""
    key = repr(sorted(env_kw.items()))
    envs = _EVAL_WORKER.setdefault("envs", {})
    if key not in envs:
        from bytemini import make_env
        from torchrl.envs import Compose, InitTracker, TransformedEnv

        envs.clear()  # one env at a time: another config's env is not needed again
        envs[key] = TransformedEnv(make_env(**env_kw), Compose(InitTracker(), last_action_transform()))
    return envs[key]


@torch.no_grad()
def _one_episode(env_kw: dict, executor_blob, max_steps: int, layout: int, env_seed: int, keep_frames,
                 threads: int = 1):
    """One evaluation episode on its layout: the env seeded with ``env_seed`` (the layout), torch's RNG
    too (sampled noise is the same for the same layout, whichever process runs it). ``executor_blob`` is
    the executor or ``(token, pickled executor)`` (a process unpickles each executor once)."""
    import pickle

    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.set_num_threads(threads)
    if isinstance(executor_blob, tuple):
        token, blob = executor_blob
        if _EVAL_WORKER.get("token") != token:
            _EVAL_WORKER.update(token=token, executor=pickle.loads(blob))
        executor = _EVAL_WORKER["executor"]
    else:
        executor = executor_blob
    env = _episode_env(env_kw)
    env.set_seed(int(env_seed))
    # the caller's torch RNG comes back as it was: run in the main process (one worker), the seeding would
    # otherwise reset it to the same state after every evaluation (steer's exploration and replay draws)
    with torch.random.fork_rng(), set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.manual_seed(int(env_seed))
        ro = env.rollout(int(max_steps), executor, break_when_any_done=True).unsqueeze(0)
    rec = episode_records(ro)[0]
    rec.update(layout=int(layout), env_seed=int(env_seed), situation=situation_key(env.base_env.sim.layout))
    frames = ro["next", "observation", "image", keep_frames][0, : rec["length"]].clone() if keep_frames else None
    return rec, ro["action"][0, : rec["length"]].clone(), frames


def _eval_pool(workers: int):
    import atexit
    import concurrent.futures as cf
    import multiprocessing as mp

    if workers not in _EVAL_POOLS:
        if not _EVAL_POOLS:
            atexit.register(close_eval_pools)
        _EVAL_POOLS[workers] = cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
    return _EVAL_POOLS[workers]


def close_eval_pools() -> None:
    """Shut the evaluation processes down (at exit, or to free their memory)."""
    for pool in _EVAL_POOLS.values():
        pool.shutdown(wait=True, cancel_futures=True)
    _EVAL_POOLS.clear()


def episode_layouts(seed: int, episodes: int, workers: int) -> list[int]:
    """The env seed of each evaluation layout ``0..episodes-1``: layout ``r * workers + i`` is worker ``i``'s
    seed of round ``r`` of a ``workers``-env batch seeded with ``seed + r * workers`` (the layouts every
    earlier evaluation used; :func:`worker_seeds`)."""
    return [worker_seeds(seed + (k // workers) * workers, workers)[k % workers] for k in range(episodes)]


@torch.no_grad()
def run_episodes(cfg, executor, *, episodes: int, seed: int, workers: int, desc: str, keep_frames: bool = False,
                 actions_out: list | None = None):
    """``episodes`` episodes of ``executor``, one per fixed layout, in ``workers`` processes.

    Layout ``k``'s env seed is :func:`episode_layouts` ``(seed, episodes, workers)[k]``, so the same
    ``seed`` gives the same layouts for every policy. Each episode runs alone in one env (no batch
    lockstep: an episode that ends early frees its process), in a pool of ``workers`` spawned processes
    (one torch thread each; the executor is pickled to them) or, for ``workers=1``, here; with
    ``collector.backend=ray`` each is one Ray task (the same call; the layouts still follow ``workers``).
    Deterministic exploration mode; sampled noise is seeded per layout. Every record names its
    ``layout`` and ``env_seed`` (the layout can be rebuilt from it, see :func:`replay_episode`).
    ``actions_out``, when given, receives each episode's executed actions ``[length, A]``, in the
    order of the records. Returns ``(records, frames)``; ``frames`` holds the head-camera images of
    the first episode (pixel mode and ``keep_frames`` only).
    """
    import pickle
    import uuid

    workers = max(1, min(int(workers), episodes))
    env_kw = env_kwargs(cfg)
    seeds = episode_layouts(seed, episodes, workers)
    cam = cfg.env.cameras[0] if (keep_frames and cfg.env.pixels) else None
    max_steps = int(cfg.task.max_steps)
    bar = progress_bar(episodes, desc)
    results = [None] * episodes
    try:
        from recipes.shoelace.ray_backend import map_tasks, use_ray

        if use_ray(cfg):  # the same calls as the pool's below, one Ray task each (docs/ray.md)
            blob = (uuid.uuid4().hex, pickle.dumps(executor))
            calls = [(env_kw, blob, max_steps, k, s, cam if k == 0 else None) for k, s in enumerate(seeds)]
            for k, result in map_tasks(cfg, _one_episode, calls, what=f"{desc} ({episodes} episodes)"):
                results[k] = result
                bar.update(1)
        elif workers == 1:
            for k, s in enumerate(seeds):
                results[k] = _one_episode(env_kw, executor, max_steps, k, s, cam if k == 0 else None,
                                          int(cfg.torch_threads))
                bar.update(1)
        else:
            import concurrent.futures as cf

            blob = (uuid.uuid4().hex, pickle.dumps(executor))
            pool = _eval_pool(workers)
            futures = {pool.submit(_one_episode, env_kw, blob, max_steps, k, s, cam if k == 0 else None): k
                       for k, s in enumerate(seeds)}
            try:
                for fut in cf.as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update(1)
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    finally:
        bar.close()
        restore_threads(cfg)
    records = [r[0] for r in results]
    if actions_out is not None:
        actions_out.extend(r[1] for r in results)
    return records, results[0][2] if results else None


def restore_threads(cfg) -> None:
    """Set ``torch_threads`` again after a ParallelEnv or collector closed.

    TorchRL's batched envs give their workers' threads back to the main process when they close
    (``torch.set_num_threads(min(initial, current + num_workers))``): training after that ran
    with two threads on a loaded 2-core machine, and the critic re-alignment slowed from ~0.2 s
    to ~4 s per update."""
    torch.set_num_threads(int(cfg.torch_threads))


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n`` (95% by default)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize_records(records: list[dict]) -> dict:
    """Per-stage rates with Wilson 95% intervals."""
    n = len(records)
    out = {"episodes": n}
    for name in STAGE_FLAG_NAMES:
        k = sum(bool(r[name]) for r in records)
        lo, hi = wilson(k, n)
        out[name] = {"rate": k / n if n else 0.0, "count": k, "ci95": [lo, hi]}
    return out


def save_frame_strip(frames: torch.Tensor, path, *, count: int = 8, title: str = "") -> None:
    """``count`` evenly spaced frames ``[T, 3, H, W]`` side by side as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = torch.linspace(0, frames.shape[0] - 1, min(count, frames.shape[0])).long()
    fig, axes = plt.subplots(1, len(idx), figsize=(1.6 * len(idx), 1.9))
    for ax, i in zip(list(axes) if len(idx) > 1 else [axes], idx.tolist()):
        ax.imshow(frames[i].permute(1, 2, 0).numpy())
        ax.set_title(f"t={i}", fontsize=7)
        ax.axis("off")
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=100)
    plt.close(fig)


def pick_clips(records: list[dict], actions: list) -> dict:
    """The first successful and the first failed episode (by layout), with their actions, for videos."""
    clips = {"success": None, "failure": None}
    for rec, a in zip(records, actions):
        kind = "success" if rec["success"] else "failure"
        if clips[kind] is None:
            clips[kind] = {"layout": rec["layout"], "env_seed": rec["env_seed"], "length": rec["length"],
                           "success": rec["success"], "actions": encode_actions(a)}
    return clips


def evaluate_policy(cfg, policy, facts, *, name: str, episodes: int, seed: int, frames_path=None) -> dict:
    """``{"summary", "episodes", "clips"}``: per-stage rates, the per-episode records (one per fixed
    layout), and the actions of one success and one failure (``None`` where there is none) for videos."""
    executor = make_executor(cfg, policy, facts)
    actions = []
    records, frames = run_episodes(cfg, executor, episodes=episodes, seed=seed, workers=int(cfg.evaluate.workers),
                                   desc=f"evaluate ({name})", keep_frames=frames_path is not None,
                                   actions_out=actions)
    if frames is not None and frames_path is not None:
        save_frame_strip(frames, frames_path, title=f"{name}: first evaluation episode")
    return {"summary": summarize_records(records), "episodes": records, "clips": pick_clips(records, actions)}


@torch.no_grad()
def replay_episode(cfg, actions: torch.Tensor, *, env_seed: int, camera: str = "head", image_size: int = 96,
                   every: int = 1):
    """Re-run one evaluation episode from its layout seed and executed actions with a camera rendering.

    The simulator is deterministic given the seed (the layout is drawn at reset) and the actions, so
    the episode is the same whatever the policy read (state-only policies included). Rendering uses
    the env's fast settings (no shadows, reflections or skybox). Returns ``(frames, outcome)``:
    ``frames`` uint8 ``[K, H, W, 3]`` (the reset frame, then every ``every``-th step and the last),
    ``outcome`` the replay's record (``success`` and stage flags), to check it against the original.
    """
    from bytemini import make_env

    kw = env_kwargs(cfg)
    kw.update(pixels=True, cameras=(camera,), image_size=int(image_size))
    env = make_env(**kw)
    try:
        env.set_seed(int(env_seed))
        td = env.reset()
        frames = [td["observation", "image", camera].clone()]
        T = actions.shape[0]
        for t in range(T):
            td = env.step(td.set("action", actions[t].to(torch.float32)))
            nxt = td["next"]
            if (t + 1) % every == 0 or t == T - 1 or bool(nxt["done"].any()):
                frames.append(nxt["observation", "image", camera].clone())
            last = nxt
            if bool(nxt["done"].any()):
                break
            td = nxt
    finally:
        env.close()
    flags = last["stage_flags"].tolist()
    outcome = {n: bool(f) for n, f in zip(STAGE_FLAG_NAMES[:4], flags[:4])}
    outcome.update(success=bool(last["reward"].sum() > 0), length=t + 1)
    return torch.stack(frames).permute(0, 2, 3, 1).contiguous(), outcome


def save_clip_gif(frames: torch.Tensor, path, *, fps: float = 10.0, max_bytes: int = 1_000_000) -> int:
    """Write ``[K, H, W, 3]`` uint8 frames as an animated GIF (atomically) under ``max_bytes``: when the
    file is larger, every second frame is dropped (at half the frame rate) until it fits. Returns the size."""
    from pathlib import Path

    from bytemini.video import save_gif

    arr = [f.numpy() for f in frames]
    while True:
        save_gif(arr, path, fps=fps)
        size = Path(path).stat().st_size
        if size <= max_bytes or len(arr) <= 2:
            return size
        arr, fps = arr[::2] + ([arr[-1]] if len(arr) % 2 == 0 else []), max(fps / 2, 1.0)
