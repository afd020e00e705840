"""MLP chunk models on state + privileged observations, as one model family.

:class:`MLPChunkModel` implements :class:`~torchrl_grrl.modules.family.ChunkModelFamily` (the
interface :class:`~torchrl_grrl.modules.GRRLModel` implements too), so a recipe is written once for
both. It reads ``("observation", "state")``, ``("observation", "privileged")`` and
``("observation", "last_action")`` (concatenated and normalised by the library's
:class:`~torchrl_grrl.modules.Normalizer`), and works in normalised action units (the flow's
``N(0, I)`` noise then matches every action dimension); every network still reads and writes *raw*
action chunks (the TD3 bounds and smoothing noise stay in raw units), except the velocity operator,
which regresses the normalised chunk written by :meth:`~MLPChunkModel.chunk_normalizer_module`
(GRRLModel's ``flow_space="normalized"`` convention). Pose targets may be relative to the
measured pose or to the last command: the data transform
:class:`~torchrl_grrl.data.actions.RelativeActions`, with the index pairs the robot supplies,
sits between the raw chunk and the networks.
"""
from __future__ import annotations

import math
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn, Tensor
from torchrl.modules import MLP

from torchrl_grrl.data.actions import episode_chunks, RelativeActions
from torchrl_grrl.modules.mlp_chunk import (MaskedChunkCritic, MLPChunkActor, MLPChunkCritic, MLPChunkFlow,
                                            RegressionProgressModel, ScalarChunkCritic)
from torchrl_grrl.modules.normalizer import Normalizer

__all__ = ["MLPChunkModel", "OBS_KEYS", "CHUNK", "NORM_CHUNK", "EGOCENTRIC_READERS", "CRITIC_ARCHS"]

#: which networks read the egocentric features (``MLPChunkModel(egocentric_readers=...)``)
EGOCENTRIC_READERS = ("all", "policy")
#: chunk-critic networks: one MLP pass per head (:class:`MLPChunkCritic`) or all heads in one masked pass
#: (:class:`MaskedChunkCritic`)
CRITIC_ARCHS = {"per_head": MLPChunkCritic, "masked": MaskedChunkCritic}

#: what every network of the family reads
OBS_KEYS = [("observation", "state"), ("observation", "privileged"), ("observation", "last_action")]
CHUNK = ("vla_action", "chunk")
NORM_CHUNK = ("vla_action", "normalized_chunk")


class _ChunkNorm(nn.Module):
    """``(state, last_action, chunk) -> normalised relative chunk``: what the velocity operator regresses."""

    def __init__(self, offset: RelativeActions, action_norm: Normalizer):
        super().__init__()
        self.offset, self.action_norm = offset, action_norm

    def forward(self, state: Tensor, last_action: Tensor, chunk: Tensor) -> Tensor:
        return self.action_norm(self.offset.to_relative(state, last_action, chunk))


class _Obs(nn.Module):
    """``[state, privileged(, command features)]`` -> normalised observation vector.

    The command features are the last action minus the measured pose on the pose entries (the
    controller's tracking error) and the last gripper / base commands; 0 after a reset (NaN).
    They are optional: a policy that sees its last command learns to repeat it (the "copycat"
    failure of behaviour cloning with action history), and stalls wherever the demos hold still."""

    def __init__(self, norm: Normalizer, offset: RelativeActions, command_features: bool = True,
                 egocentric=((), ()), read_egocentric: bool = True, goal_points=()):
        super().__init__()
        self.norm, self.offset, self.command_features = norm, offset, command_features
        anchors, points = egocentric
        # goal points: a point chosen among candidates by weights in the privileged vector (a one-hot:
        # e.g. the instructed eyelet among all of them); an MLP selects by a one-hot only coarsely, and
        # a precise approach needs the chosen point's offset from the grippers and the other chosen points
        # flattened over the selections (they may have different candidate counts): index k of the flat
        # lists belongs to selection seg[k], and a [G, K] 0/1 matrix sums each selection's weighted candidates
        weights = [int(i) for w, _ in goal_points for i in w]
        candidates = [list(map(int, t)) for _, c in goal_points for t in c]
        seg = torch.tensor([g for g, (w, _) in enumerate(goal_points) for _ in w], dtype=torch.long)
        self.register_buffer("goal_weights", torch.as_tensor(weights, dtype=torch.long), persistent=False)
        self.register_buffer("goal_candidates", torch.as_tensor(candidates, dtype=torch.long).reshape(-1, 3),
                             persistent=False)
        self.register_buffer("goal_sum", (seg == torch.arange(len(goal_points))[:, None]).float(), persistent=False)
        # index triplets: anchors in the state (e.g. the grippers' positions), points in the privileged
        # vector (e.g. object keypoints); their differences are what a precise reach needs, and an MLP
        # computes differences of its inputs only coarsely. Buffers (not persistent: the model's kwargs
        # rebuild them), so they follow the model to its device instead of being made on every call
        self.register_buffer("anchors", torch.as_tensor(anchors, dtype=torch.long).reshape(-1, 3), persistent=False)
        self.register_buffer("points", torch.as_tensor(points, dtype=torch.long).reshape(-1, 3), persistent=False)
        # a reader without the egocentric block (e.g. the critics when only the policy reads it) shares
        # the one normaliser, fitted on the full vector, and keeps every other column of it
        block = egocentric_width(len(anchors), len(points), len(goal_points))
        self.read_egocentric = bool(read_egocentric) or not block
        columns = torch.arange(norm.size)
        if not self.read_egocentric:  # the block sits after [state, privileged], before the command features
            ego = block
            start = norm.size - ego - (offset.select.shape[1] if command_features else 0)
            columns = torch.cat([columns[:start], columns[start + ego:]])
        self.register_buffer("columns", columns, persistent=False)

    @property
    def size(self) -> int:
        """Width of the vector this reader returns."""
        return self.columns.numel()

    def features(self, state: Tensor, privileged: Tensor, last_action: Tensor, egocentric: bool = True) -> Tensor:
        parts = [state, privileged]
        if egocentric and self.anchors.numel() and self.points.numel():
            pts, anc = privileged[..., self.points], state[..., self.anchors]  # [..., P, 3], [..., A, 3]
            parts.append((pts.unsqueeze(-3) - anc.unsqueeze(-2)).flatten(-3))
        if egocentric and self.goal_sum.shape[0]:
            weighted = privileged[..., self.goal_weights].unsqueeze(-1) * privileged[..., self.goal_candidates]
            goal = torch.matmul(self.goal_sum.to(weighted.dtype), weighted)  # [..., G, 3]
            anc = state[..., self.anchors]  # [..., A, 3]
            parts.append((goal.unsqueeze(-2) - anc.unsqueeze(-3)).flatten(-3))  # every goal minus every anchor
            i, j = torch.triu_indices(goal.shape[-2], goal.shape[-2], 1, device=goal.device)
            parts.append((goal[..., i, :] - goal[..., j, :]).flatten(-2))  # every pair of goals
        if self.command_features:
            command = last_action - self.offset.measured(state)
            parts.append(torch.where(torch.isnan(command), torch.zeros_like(command), command))
        return torch.cat(parts, -1)

    def forward(self, state: Tensor, privileged: Tensor, last_action: Tensor) -> Tensor:
        if self.read_egocentric:
            return self.norm(self.features(state, privileged, last_action))
        mean, std = self.norm.mean[self.columns], self.norm.std[self.columns]
        return (self.features(state, privileged, last_action, egocentric=False) - mean) / std


def _as_lists(value):
    """``value`` with every tuple (nested ones included) turned into a list, as :attr:`MLPChunkModel.kwargs`
    stores its sequences."""
    return [_as_lists(v) for v in value] if isinstance(value, (list, tuple)) else value


def egocentric_width(anchors: int, points: int, goals: int) -> int:
    """Width of the egocentric block: every point and goal minus every anchor, every pair of goals."""
    return 3 * (anchors * points + goals * anchors + goals * (goals - 1) // 2)


class _Flow(nn.Module):
    def __init__(self, obs: _Obs, flow: MLPChunkFlow, action_norm: Normalizer, offset: RelativeActions):
        super().__init__()
        self.obs, self.flow, self.action_norm, self.offset = obs, flow, action_norm, offset

    def forward(self, state, privileged, last_action, noise):
        out = self.action_norm.denormalize(self.flow(self.obs(state, privileged, last_action), noise))
        return self.offset.to_absolute(state, last_action, out)

    def velocity(self, state, privileged, last_action, noisy_chunk, time):
        return self.flow.velocity(self.obs(state, privileged, last_action), noisy_chunk, time)


class _Critic(nn.Module):
    def __init__(self, obs: _Obs, critic: MLPChunkCritic | MaskedChunkCritic, chunk_norm: _ChunkNorm):
        super().__init__()
        self.obs, self.critic, self.chunk_norm = obs, critic, chunk_norm

    def forward(self, state, privileged, last_action, chunk):
        return self.critic(self.obs(state, privileged, last_action), self.chunk_norm(state, last_action, chunk))


class _Actor(nn.Module):
    def __init__(self, obs: _Obs, actor: MLPChunkActor, action_norm: Normalizer, scale: float,
                 offset: RelativeActions):
        super().__init__()
        self.obs, self.actor, self.action_norm, self.scale, self.offset = obs, actor, action_norm, scale, offset

    def forward(self, state, privileged, last_action):
        # tanh-bounded in normalised units (±scale std), then back to raw actions
        out = self.action_norm.denormalize(self.scale * self.actor(self.obs(state, privileged, last_action)))
        return self.offset.to_absolute(state, last_action, out)


class _NoisePredictor(nn.Module):
    def __init__(self, obs: _Obs, obs_dim, horizon, action_dim, hidden, bound):
        super().__init__()
        self.obs, self.shape, self.bound = obs, (horizon, action_dim), bound
        self.net = MLP(in_features=obs_dim, out_features=horizon * action_dim, num_cells=list(hidden),
                       activation_class=nn.SiLU)
        last = self.net[-1]
        nn.init.zeros_(last.weight)  # starts at the mean noise: the unsteered policy
        nn.init.zeros_(last.bias)

    def forward(self, state, privileged, last_action):
        out = self.net(self.obs(state, privileged, last_action)).unflatten(-1, self.shape)
        return self.bound * torch.tanh(out / self.bound) if self.bound else out


class _NoiseCritic(nn.Module):
    def __init__(self, obs: _Obs, obs_dim, horizon, action_dim, hidden, num_atoms):
        super().__init__()
        self.obs = obs
        self.net = MLP(in_features=obs_dim + horizon * action_dim, out_features=num_atoms,
                       num_cells=list(hidden), activation_class=nn.ReLU)

    def forward(self, state, privileged, last_action, noise):
        return self.net(torch.cat([self.obs(state, privileged, last_action), noise.flatten(-2)], -1))


class _ConcatRegression(nn.Module):
    def __init__(self, obs: _Obs, net: nn.Module):
        super().__init__()
        self.obs, self.net = obs, net

    def forward(self, state, privileged, last_action):
        return self.net(self.obs(state, privileged, last_action))


class _ConcatScalarCritic(nn.Module):
    def __init__(self, obs: _Obs, chunk_norm: _ChunkNorm, net: nn.Module):
        super().__init__()
        self.obs, self.chunk_norm, self.net = obs, chunk_norm, net

    def forward(self, state, privileged, last_action, chunk):
        return self.net(self.obs(state, privileged, last_action), self.chunk_norm(state, last_action, chunk))


class MLPChunkModel(nn.Module):
    """Flow policy, chunk critics, TD3+BC actor, noise predictor and noise critic on state + privileged.

    Keyword Args:
        state_dim (int), privileged_dim (int), action_dim (int): sizes.
        chunk_len (int): ``H``.
        hidden (sequence of int): hidden sizes of every MLP.
        num_atoms (int): atoms of the categorical critics.
        num_critics (int): chunk critics (TD3's twins).
        flow_steps (int): Euler steps of the flow.
        noise_bound (float or None): tanh bound (finite, > 0) of the predicted noise; ``None``: unbounded.
        actor_scale (float): the TD3+BC actor's range in normalised units.
        relative_pairs (sequence of (int, int)): ``(action index, state index)`` of the pose
            entries predicted relative to a reference pose, supplied by the robot (e.g.
            ``bytemini.ACTION_STATE_PAIRS``); empty: every action entry is absolute.
        relative_to (str): the reference of :class:`~torchrl_grrl.data.actions.RelativeActions`:
            ``"command"`` (the previous commanded pose, read from ``("observation", "last_action")``),
            ``"measured"`` (the measured pose) or ``"none"``.
        critic_init_value (float or None): initial value of the chunk critics' distributions
            (``MLPChunkCritic(init_value=...)``); ``None``: PyTorch's default init.
        command_features (bool): whether the networks also read the last command relative to the
            measured pose (see ``_Obs``). ``("observation", "last_action")`` is read either way
            (``relative_to="command"`` needs it).
        egocentric (pair of sequences of index triplets): ``(anchors, points)``: the networks also
            read every point (a triplet of privileged indices, e.g. a keypoint's position) minus every
            anchor (a triplet of state indices, e.g. a gripper's position), supplied by the robot;
            empty (default): none.
        goal_points (sequence of (weights, candidates)): each a point chosen among ``candidates``
            (privileged index triplets) by ``weights`` (as many privileged indices, e.g. a one-hot of
            the instructed target), supplied by the robot: the networks also read every chosen point
            minus every egocentric anchor and the difference of every pair of chosen points (read by
            the same networks as the egocentric features); empty (default): none.
        critic_arch (str): the chunk critics' network: ``"per_head"`` (default,
            :class:`~torchrl_grrl.modules.MLPChunkCritic`, one MLP pass per head) or ``"masked"``
            (:class:`~torchrl_grrl.modules.MaskedChunkCritic`, every head in one masked pass).
        egocentric_readers (str): which networks read those features: ``"all"`` (default) or
            ``"policy"`` (the flow policy and the noise predictor, the networks that act; the critics,
            the TD3+BC actor, the noise critic and the progress baselines read the rest of the vector,
            normalised with the same statistics).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> m = MLPChunkModel(state_dim=4, privileged_dim=3, action_dim=2, chunk_len=5, hidden=(16,))
        >>> td = TensorDict({"observation": {"state": torch.randn(7, 4), "privileged": torch.randn(7, 3),
        ...                                  "last_action": torch.randn(7, 2)}}, [7])
        >>> m.policy()(td)["vla_action", "chunk"].shape
        torch.Size([7, 5, 2])
    """

    checkpoint_tag = "torchrl_grrl.MLPChunkModel"
    #: keyword arguments added after checkpoints were saved, at the value such checkpoints were made with
    _ADDED_KWARGS = {"critic_arch": "per_head"}
    #: the networks read no instruction (one task per model)
    reads_instruction = False

    def __init__(self, *, state_dim: int, privileged_dim: int, action_dim: int, chunk_len: int,
                 hidden=(256, 256), num_atoms: int = 51, num_critics: int = 2, flow_steps: int = 10,
                 noise_bound: float | None = None, actor_scale: float = 3.0, relative_pairs=(),
                 relative_to: str = "command", critic_init_value: float | None = None,
                 command_features: bool = True, egocentric=((), ()), egocentric_readers: str = "all",
                 goal_points=(), critic_arch: str = "per_head"):
        super().__init__()
        if critic_arch not in CRITIC_ARCHS:
            raise ValueError(f"critic_arch must be one of {tuple(CRITIC_ARCHS)}, got {critic_arch!r}.")
        if egocentric_readers not in EGOCENTRIC_READERS:
            raise ValueError(f"egocentric_readers must be one of {EGOCENTRIC_READERS}, got {egocentric_readers!r}.")
        # 0 would silently disable the bound (None is the switch); inf gives inf * tanh(y / inf) = NaN noise
        if noise_bound is not None and not (math.isfinite(noise_bound) and noise_bound > 0):
            raise ValueError(f"noise_bound must be finite and > 0, or None (unbounded), got {noise_bound}.")
        self.kwargs = dict(state_dim=state_dim, privileged_dim=privileged_dim, action_dim=action_dim,
                           chunk_len=chunk_len, hidden=list(hidden), num_atoms=num_atoms,
                           num_critics=num_critics, flow_steps=flow_steps, noise_bound=noise_bound,
                           actor_scale=actor_scale, relative_pairs=[list(map(int, p)) for p in relative_pairs],
                           relative_to=relative_to, critic_init_value=critic_init_value,
                           command_features=bool(command_features),
                           egocentric=[[list(map(int, t)) for t in egocentric[0]],
                                       [list(map(int, t)) for t in egocentric[1]]],
                           egocentric_readers=egocentric_readers,
                           goal_points=[[list(map(int, w)), [list(map(int, t)) for t in c]] for w, c in goal_points],
                           critic_arch=critic_arch)
        for w, c in self.kwargs["goal_points"]:
            if len(w) != len(c) or not len(w):
                raise ValueError(f"goal_points: each entry needs as many weight indices as candidate points "
                                 f"(and at least one), got {len(w)} weights and {len(c)} candidates.")
        obs_dim = self.obs_dim
        H, A = chunk_len, action_dim
        self.chunk_len, self.action_dim, self.num_atoms = H, A, num_atoms
        self.obs_normalizer = Normalizer(obs_dim)
        self.action_normalizer = Normalizer(action_dim)
        self.offset = RelativeActions(state_dim, A, relative_pairs, relative_to)
        goals = self.kwargs["goal_points"]
        obs = _Obs(self.obs_normalizer, self.offset, command_features, self.kwargs["egocentric"], goal_points=goals)
        # the value side (critics, TD3+BC actor, noise critic, progress baselines) reads its own view
        value_obs = obs if egocentric_readers == "all" else _Obs(
            self.obs_normalizer, self.offset, command_features, self.kwargs["egocentric"], read_egocentric=False,
            goal_points=goals)
        value_dim = value_obs.size
        self.chunk_norm = _ChunkNorm(self.offset, self.action_normalizer)
        # flow in normalised units; clip at ±6 std (never binding on real data)
        self.flow = _Flow(obs, MLPChunkFlow(obs_dim, A, H, hidden=hidden, num_steps=flow_steps, low=-6.0, high=6.0),
                          self.action_normalizer, self.offset)
        self.critics = nn.ModuleList(
            _Critic(value_obs, CRITIC_ARCHS[critic_arch](value_dim, A, H, num_atoms=num_atoms, hidden=hidden,
                                                        init_value=critic_init_value), self.chunk_norm)
            for _ in range(num_critics)
        )
        self.actor = _Actor(value_obs, MLPChunkActor(value_dim, A, H, hidden=hidden), self.action_normalizer,
                            actor_scale, self.offset)
        self.noise_predictor = _NoisePredictor(obs, obs_dim, H, A, hidden, noise_bound)
        self.noise_critic = _NoiseCritic(value_obs, value_dim, H, A, hidden, num_atoms)

    @property
    def value_obs(self) -> _Obs:
        """The value side's observation reader (not a submodule of its own: the state dict stays that of
        the networks that use it)."""
        return self.critics[0].obs

    @property
    def obs_dim(self) -> int:
        """Width of the observation vector the networks read."""
        k = self.kwargs
        command = k["action_dim"] if k.get("command_features", True) else 0
        anchors, points = k.get("egocentric", ((), ()))
        ego = egocentric_width(len(anchors), len(points), len(k.get("goal_points", ())))
        return k["state_dim"] + k["privileged_dim"] + command + ego

    # -- data-dependent state -------------------------------------------------------
    def fit_normalizers(self, *, state: Tensor, privileged: Tensor, last_action: Tensor, action: Tensor,
                        pad: Tensor | None = None) -> MLPChunkModel:
        """Observation stats from ``[N, *]`` rows; action stats from ``action`` ``[N, A]`` or chunks
        ``[N, H, A]`` (``pad`` ``[N, H]`` True = padded step), relative to each row's offset."""
        self.obs_normalizer.fit(self.flow.obs.features(state, privileged, last_action))
        offset = self.offset(state, last_action)
        rel = action - (offset if action.dim() == 3 else offset[..., 0, :])
        self.action_normalizer.fit(rel, None if pad is None else ~pad)
        return self

    def fit_normalizers_to_rows(self, rows: TensorDictBase, keep: Tensor | None = None) -> MLPChunkModel:
        """Fit the normalisers on dataset rows ``[N]`` stored episode by episode (``"episode"`` ids),
        using those where ``keep`` is True (all by default): the action statistics are those of whole
        chunks (:func:`~torchrl_grrl.data.actions.episode_chunks`), relative to each row's offset."""
        keep = torch.ones(rows.shape[0], dtype=torch.bool) if keep is None else keep
        chunks, pad = episode_chunks(rows["action"], rows["episode"], self.chunk_len)
        return self.fit_normalizers(state=rows[OBS_KEYS[0]][keep], privileged=rows[OBS_KEYS[1]][keep],
                                    last_action=rows[OBS_KEYS[2]][keep], action=chunks[keep], pad=pad[keep])

    def freeze_backbone(self, frozen: bool = True) -> MLPChunkModel:
        return self  # no shared backbone: the critic heads are the whole critic

    def critic_shared_parameters(self) -> list[nn.Parameter]:
        """``[]``: the critics share only buffers (the normalisers) with the other networks."""
        return []

    # -- TensorDict networks (the family interface) -----------------------------------
    def policy(self) -> TensorDictModule:
        return TensorDictModule(self.flow, [*OBS_KEYS, "noise"], [CHUNK])

    def velocity_network(self) -> TensorDictModule:
        return TensorDictModule(self.flow, [*OBS_KEYS, ("flow", "noisy_chunk"), ("flow", "time")],
                                [("flow", "velocity")], method="velocity")

    def chunk_normalizer_module(self, in_key=CHUNK, out_key=NORM_CHUNK) -> TensorDictModule:
        return TensorDictModule(self.chunk_norm, in_keys=[OBS_KEYS[0], OBS_KEYS[2], in_key], out_keys=[out_key])

    def qvalue_network(self, index: int = 0) -> TensorDictModule:
        return TensorDictModule(self.critics[index], [*OBS_KEYS, CHUNK], ["state_action_value_logits"])

    def qvalue_networks(self) -> list[TensorDictModule]:
        return [self.qvalue_network(i) for i in range(len(self.critics))]

    def actor_network(self) -> TensorDictModule:
        return TensorDictModule(self.actor, OBS_KEYS, [CHUNK])

    def noise_predictor_network(self) -> TensorDictModule:
        return TensorDictModule(self.noise_predictor, OBS_KEYS, ["noise"])

    def noise_critic_network(self) -> TensorDictModule:
        return TensorDictModule(self.noise_critic, [*OBS_KEYS, "noise"], ["noise_value_logits"])

    def steered_policy(self) -> TensorDictSequential:
        return TensorDictSequential(self.noise_predictor_network(), self.policy())

    def progress_baselines(self) -> tuple[TensorDictModule, TensorDictModule, TensorDictModule]:
        """``(regression, scalar critic, scalar actor)``: fresh ablation baselines of the progress model
        (paper Sec. 3.1, :mod:`torchrl_grrl.data.progress_baselines`) sharing this model's normalisers.
        The regression writes ``"progress_regression"``, the scalar critic ``"state_action_value"``."""
        k = self.kwargs
        obs = self.value_obs  # the model's own value-side observation vector (normalisers, features)
        obs_dim, hidden = obs.size, tuple(k["hidden"])
        reg = TensorDictModule(_ConcatRegression(obs, RegressionProgressModel(obs_dim, hidden=hidden)),
                               OBS_KEYS, ["progress_regression"])
        scalar = TensorDictModule(
            _ConcatScalarCritic(obs, self.chunk_norm,
                                ScalarChunkCritic(obs_dim, k["action_dim"], k["chunk_len"], hidden=hidden)),
            [*OBS_KEYS, CHUNK], ["state_action_value"])
        actor = TensorDictModule(
            _Actor(obs, MLPChunkActor(obs_dim, k["action_dim"], k["chunk_len"], hidden=hidden),
                   self.action_normalizer, k["actor_scale"], self.offset), OBS_KEYS, [CHUNK])
        return reg, scalar, actor

    # -- checkpoints ------------------------------------------------------------------
    def checkpoint_init(self) -> dict:
        """The constructor's keyword arguments."""
        return dict(self.kwargs)

    @classmethod
    def from_checkpoint_init(cls, init: dict) -> MLPChunkModel:
        return cls(**init)

    @staticmethod
    def checkpoint_diff(expected: dict, init: dict) -> dict[str, tuple]:
        """Keyword arguments of ``expected`` that differ from the saved ones (sequences compare as
        lists: the checkpoint stores ``hidden=(16,)`` as ``[16]``)."""
        saved = {**MLPChunkModel._ADDED_KWARGS, **init}
        return {k: (v, saved.get(k)) for k, v in expected.items() if _as_lists(saved.get(k)) != _as_lists(v)}

    def save(self, path: str | Path) -> Path:
        """Write a self-contained checkpoint atomically (:func:`~torchrl_grrl.modules.checkpoint.save_checkpoint`)."""
        from torchrl_grrl.modules.checkpoint import save_checkpoint

        return save_checkpoint(self, path)

    @classmethod
    def load(cls, path: str | Path, *, map_location=None) -> MLPChunkModel:
        """Rebuild a model from :meth:`save`; a checkpoint of another family raises ``CheckpointError``."""
        from torchrl_grrl.modules.checkpoint import load_checkpoint

        return load_checkpoint(path, family=cls, map_location=map_location)
