"""Sparse terminal-success rewards and hindsight failures (paper Sec. 3.1).

The paper's chunk-level reward is

.. math::

    r(o_t, l, s_t, a_t) = \\gamma^{T-t}\\,\\mathbb{I}(\\tau) \\text{ if } t > T-k, \\text{ else } 0,

with steps numbered ``t = 1..T``. Per step that is a single reward
``r[T-1] = I(tau)`` on the last transition (0-based) and zero elsewhere: the
``k``-step chunk target ``sum_j gamma^j r[t+j] + gamma^k V(s[t+k])`` of a
critic then equals ``gamma^(T-1-t) I(tau)`` for every 0-based ``t`` (the
paper's ``gamma^(T-t)`` in 1-based steps), whether the chunk reaches the end
(the reward term) or not (the bootstrap term). :func:`terminal_success_reward`
writes exactly that; :func:`hindsight_failures` adds, for every retry keyframe
``m_i`` of a successful trajectory, the failed prefix ``tau[0:m_i]``
(terminated, reward 0).
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_grrl.data.dataset import TrajectoryDataset, TrajectoryMetadata
from torchrl_grrl.data.mirror import _hindsight_failures, _mirror_twins

__all__ = [
    "terminal_success_reward",
    "hindsight_failures",
    "add_hindsight_failures",
    "discounted_return",
]


def _set_end(traj: TensorDictBase, *, reward: float, terminated: bool,
             reward_key: NestedKey, done_key: NestedKey, terminated_key: NestedKey,
             truncated_key: NestedKey) -> TensorDictBase:
    T = traj.shape[0]
    out = traj.clone()
    ref = traj.get(reward_key, None)
    r = torch.zeros(T, 1) if ref is None else torch.zeros_like(ref)
    r.reshape(T, -1)[-1] = reward
    out.set(reward_key, r)
    keys = traj.keys(True)

    def flag(key, value: bool) -> torch.Tensor:
        # shaped like the trajectory's own entry (e.g. [T] or [T, 1]), so appended rows keep the schema
        ref = traj.get(key, None)
        shape = (T, 1) if ref is None else tuple(ref.shape)
        f = torch.zeros(shape, dtype=torch.bool)
        f[-1] = value
        return f

    out.set(done_key, flag(done_key, True))
    # data that only carry done (done = terminal) keep their schema; a time-out needs the two flags
    both = done_key not in keys or not terminated
    for key, value in ((terminated_key, terminated), (truncated_key, not terminated)):
        if both or key in keys:
            out.set(key, flag(key, value))
    return out


def terminal_success_reward(
    traj: TensorDictBase,
    success: bool,
    *,
    terminated: bool = True,
    reward_key: NestedKey = ("next", "reward"),
    done_key: NestedKey = ("next", "done"),
    terminated_key: NestedKey = ("next", "terminated"),
    truncated_key: NestedKey = ("next", "truncated"),
) -> TensorDictBase:
    """A copy of ``traj`` with the paper's sparse reward: ``r[T-1] = I(tau)``, 0 elsewhere.

    Args:
        traj (TensorDict): a ``[T]`` TED trajectory.
        success (bool): ``I(tau)``.

    Keyword Args:
        terminated (bool): whether the last step is terminal (success and
            failure are both absorbing; pass ``False`` for a time-out that
            should bootstrap). Defaults to ``True``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action": torch.zeros(4, 1)}, [4])
        >>> terminal_success_reward(td, True)["next", "reward"].flatten()
        tensor([0., 0., 0., 1.])
    """
    if traj.ndim != 1 or traj.shape[0] == 0:
        raise ValueError(f"terminal_success_reward: expected a [T>0] trajectory, got {tuple(traj.shape)}.")
    return _set_end(traj, reward=float(bool(success)), terminated=terminated,
                    reward_key=reward_key, done_key=done_key,
                    terminated_key=terminated_key, truncated_key=truncated_key)


def hindsight_failures(
    traj: TensorDictBase,
    retry_keyframes: Sequence[int],
    **keys,
) -> list[TensorDictBase]:
    """The failed prefixes ``tau[0:m_i]`` of a successful trajectory, terminated with reward 0.

    Args:
        traj (TensorDict): a successful ``[T]`` TED trajectory.
        retry_keyframes (sequence of int): ``m_0 < ... < m_{M-1}``, each in ``1..T-1``.

    Keyword Args:
        **keys: the reward/done/terminated/truncated keys of
            :func:`terminal_success_reward`.

    Returns:
        ``M`` trajectories; the ``i``-th has ``m_i`` steps (steps ``0..m_i-1``,
        its last ``next`` observation is the state where retry ``i`` starts).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action": torch.arange(6.0).unsqueeze(-1)}, [6])
        >>> fails = hindsight_failures(td, [2, 5])
        >>> [f.shape[0] for f in fails], fails[1]["next", "reward"].sum().item()
        ([2, 5], 0.0)
    """
    T = traj.shape[0]
    ms = [int(m) for m in retry_keyframes]
    if ms != sorted(set(ms)) or any(m < 1 or m >= T for m in ms):
        raise ValueError(
            f"hindsight_failures: retry keyframes must be strictly increasing in 1..{T - 1} "
            f"(trajectory of {T} steps), got {list(retry_keyframes)}."
        )
    defaults = dict(reward_key=("next", "reward"), done_key=("next", "done"),
                    terminated_key=("next", "terminated"), truncated_key=("next", "truncated"))
    unknown = set(keys) - set(defaults)
    if unknown:
        raise TypeError(f"hindsight_failures: unknown keyword arguments {sorted(unknown)}.")
    defaults.update(keys)
    return [_set_end(traj[:m], reward=0.0, terminated=True, **defaults) for m in ms]


def add_hindsight_failures(dataset: TrajectoryDataset, *, drop_annotations: bool = False) -> range:
    """Append the hindsight failures of every successful trajectory that has retry keyframes.

    Trajectories already expanded (a ``"hindsight"`` child exists) are
    skipped, so calling this twice adds nothing the second time; so are the
    keyframes of a trajectory whose mirror image's failure at that keyframe is
    mirrored already (after :func:`~torchrl_grrl.data.mirror.append_mirrored`,
    that copy is this trajectory's failure). Keyframes at ``T`` (a retry at
    the very end) give no proper prefix and are skipped. The failures keep the
    dataset's schema: the done flags are shaped like the trajectory's, and
    ``terminated`` / ``truncated`` are written only where the data have them.

    Keyword Args:
        drop_annotations (bool): see :meth:`TrajectoryDataset.append`.

    Returns:
        the indices of the added trajectories.
    """
    meta = dataset.metadata
    expanded = {m.parent for m in meta if m.source == "hindsight"}
    twins = _mirror_twins(meta)
    failures = _hindsight_failures(meta)
    new_trajs, new_meta = [], []
    for i, m in enumerate(meta):
        if not m.success or not m.retry_keyframes or i in expanded or m.source == "hindsight":
            continue
        traj = dataset.trajectory(i, annotations=False).clone()
        T = traj.shape[0]
        keyframes = [k for k in m.retry_keyframes if k < T]
        if i in twins:  # the image's failure at k, mirrored, is this trajectory's failure at k
            keyframes = [k for k in keyframes if failures.get((twins[i], k)) not in twins]
        if not keyframes:
            continue
        for k, fail in zip(keyframes, hindsight_failures(traj, keyframes)):
            new_trajs.append(fail)
            new_meta.append(TrajectoryMetadata(
                m.instruction, False, labels_known=m.labels_known, source="hindsight",
                parent=i, policy_version=m.policy_version, extra={"retry_keyframe": k},
            ))
    if not new_trajs:
        return range(dataset.num_trajectories, dataset.num_trajectories)
    return dataset.append(new_trajs, new_meta, drop_annotations=drop_annotations)


def discounted_return(reward: torch.Tensor, done: torch.Tensor, gamma: float) -> torch.Tensor:
    """Monte-Carlo return-to-go ``G_t = r_t + gamma (1 - done_t) G_{t+1}`` along the last dim.

    Examples:
        >>> r = torch.tensor([0.0, 0.0, 1.0]); d = torch.tensor([False, False, True])
        >>> discounted_return(r, d, 0.5)
        tensor([0.2500, 0.5000, 1.0000])
    """
    out = torch.zeros_like(reward, dtype=torch.float64)
    g = torch.zeros_like(reward[..., 0], dtype=torch.float64)
    for t in range(reward.shape[-1] - 1, -1, -1):
        g = reward[..., t].double() + gamma * (~done[..., t]).double() * g
        out[..., t] = g
    return out.to(reward.dtype)
