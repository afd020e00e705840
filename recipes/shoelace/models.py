"""The quick preset's state-only model: the library's MLP chunk models behind one interface.

:class:`StateMLPModel` exposes the network builders of
:class:`torchrl_grrl.modules.GRRLModel` (``policy()``, ``velocity_network()``,
``qvalue_networks()``, ``actor_network()``, ``noise_predictor_network()``,
``noise_critic_network()``, ``chunk_normalizer_module()``, ...) so every stage
is written once for both presets. It reads ``("observation", "state")`` and
``("observation", "privileged")`` (concatenated and normalised by the
library's :class:`~torchrl_grrl.modules.Normalizer`), and works in normalised
action units (the flow's ``N(0, I)`` noise then matches every action
dimension); every network still reads and writes *raw* action chunks, except
the velocity operator, which regresses the normalised chunk written by
:meth:`chunk_normalizer_module` (GRRLModel's ``flow_space="normalized"``
convention).
"""
from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import nn, Tensor
from torchrl.modules import MLP

from torchrl_grrl.modules import GRRLConfig, GRRLModel, Normalizer, WordTokenizer
from torchrl_grrl.modules.mlp_chunk import MLPChunkActor, MLPChunkCritic, MLPChunkFlow

__all__ = ["StateMLPModel", "build_model", "load_model", "episode_chunks", "OBS_KEYS", "CHUNK", "NORM_CHUNK"]

OBS_KEYS = [("observation", "state"), ("observation", "privileged"), ("observation", "last_action")]
CHUNK = ("vla_action", "chunk")
NORM_CHUNK = ("vla_action", "normalized_chunk")
RELATIVE_TO = ("command", "measured", "none")


class _Offset(nn.Module):
    """``(state, last_action) -> [..., 1, A]``: the pose each relative action entry is measured from.

    ``pairs`` (action index, state index), e.g. :data:`bytemini.ACTION_STATE_PAIRS`, name the
    pose entries. ``relative_to="command"``: the previous commanded pose (the last action; the
    measured pose after a reset, where it is NaN); ``"measured"``: the measured pose. The networks
    work on ``chunk - offset``: a pose target relative to the current one, whose spread (and so the
    regression error in raw units) is far smaller than the absolute pose's. Relative to the
    *command*, holding still is exactly 0; relative to the measured pose it is the controller's
    tracking error (several mm), which closed-loop replanning integrates into a drift.
    """

    def __init__(self, state_dim: int, action_dim: int, pairs=(), relative_to: str = "command"):
        super().__init__()
        if relative_to not in RELATIVE_TO:
            raise ValueError(f"relative_to must be one of {RELATIVE_TO}, got {relative_to!r}.")
        select = torch.zeros(state_dim, action_dim)
        for a, s in pairs:
            if not (0 <= int(a) < action_dim and 0 <= int(s) < state_dim):
                raise ValueError(f"relative_pairs: ({a}, {s}) is out of range for action_dim {action_dim}, "
                                 f"state_dim {state_dim}.")
            select[int(s), int(a)] = 1.0
        # a 0/1 selection matrix (not index writes): works under vmap (critic ensembles)
        self.register_buffer("select", select, persistent=False)
        self.register_buffer("mask", select.sum(0).clamp_max(1.0), persistent=False)
        self.relative_to = relative_to

    def measured(self, state: Tensor) -> Tensor:
        """``[..., A]``: the measured pose on the pair entries, 0 elsewhere."""
        return state @ self.select

    def forward(self, state: Tensor, last_action: Tensor) -> Tensor:
        measured = self.measured(state)
        if self.relative_to == "none":
            return torch.zeros_like(measured).unsqueeze(-2)
        if self.relative_to == "measured":
            return measured.unsqueeze(-2)
        command = torch.where(torch.isnan(last_action), measured, last_action) * self.mask
        return command.unsqueeze(-2)


class _ChunkNorm(nn.Module):
    """``(state, last_action, chunk) -> normalised relative chunk``: what the velocity operator regresses."""

    def __init__(self, offset: _Offset, action_norm: Normalizer):
        super().__init__()
        self.offset, self.action_norm = offset, action_norm

    def forward(self, state: Tensor, last_action: Tensor, chunk: Tensor) -> Tensor:
        return self.action_norm(chunk - self.offset(state, last_action))


class _Obs(nn.Module):
    """``[state, privileged(, command features)]`` -> normalised observation vector.

    The command features are the last action minus the measured pose on the pose entries (the
    controller's tracking error) and the last gripper / base commands; 0 after a reset (NaN).
    They are optional: a policy that sees its last command learns to repeat it (the "copycat"
    failure of behaviour cloning with action history), and stalls wherever the demos hold still."""

    def __init__(self, norm: Normalizer, offset: _Offset, command_features: bool = True):
        super().__init__()
        self.norm, self.offset, self.command_features = norm, offset, command_features

    def features(self, state: Tensor, privileged: Tensor, last_action: Tensor) -> Tensor:
        if not self.command_features:
            return torch.cat([state, privileged], -1)
        command = last_action - self.offset.measured(state)
        command = torch.where(torch.isnan(command), torch.zeros_like(command), command)
        return torch.cat([state, privileged, command], -1)

    def forward(self, state: Tensor, privileged: Tensor, last_action: Tensor) -> Tensor:
        return self.norm(self.features(state, privileged, last_action))


class _Flow(nn.Module):
    def __init__(self, obs: _Obs, flow: MLPChunkFlow, action_norm: Normalizer, offset: _Offset):
        super().__init__()
        self.obs, self.flow, self.action_norm, self.offset = obs, flow, action_norm, offset

    def forward(self, state, privileged, last_action, noise):
        out = self.action_norm.denormalize(self.flow(self.obs(state, privileged, last_action), noise))
        return out + self.offset(state, last_action)

    def velocity(self, state, privileged, last_action, noisy_chunk, time):
        return self.flow.velocity(self.obs(state, privileged, last_action), noisy_chunk, time)


class _Critic(nn.Module):
    def __init__(self, obs: _Obs, critic: MLPChunkCritic, chunk_norm: _ChunkNorm):
        super().__init__()
        self.obs, self.critic, self.chunk_norm = obs, critic, chunk_norm

    def forward(self, state, privileged, last_action, chunk):
        return self.critic(self.obs(state, privileged, last_action), self.chunk_norm(state, last_action, chunk))


class _Actor(nn.Module):
    def __init__(self, obs: _Obs, actor: MLPChunkActor, action_norm: Normalizer, scale: float, offset: _Offset):
        super().__init__()
        self.obs, self.actor, self.action_norm, self.scale, self.offset = obs, actor, action_norm, scale, offset

    def forward(self, state, privileged, last_action):
        # tanh-bounded in normalised units (±scale std), then back to raw actions
        out = self.action_norm.denormalize(self.scale * self.actor(self.obs(state, privileged, last_action)))
        return out + self.offset(state, last_action)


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


class StateMLPModel(nn.Module):
    """Flow policy, chunk critics, TD3+BC actor, noise predictor and noise critic on state + privileged.

    Keyword Args:
        state_dim (int), privileged_dim (int), action_dim (int): sizes.
        chunk_len (int): ``H``.
        hidden (sequence of int): hidden sizes of every MLP.
        num_atoms (int): atoms of the categorical critics.
        num_critics (int): chunk critics (TD3's twins).
        flow_steps (int): Euler steps of the flow.
        noise_bound (float or None): tanh bound of the predicted noise.
        actor_scale (float): the TD3+BC actor's range in normalised units.
        relative_pairs (sequence of (int, int)): ``(action index, state index)`` of the pose
            entries predicted relative to the measured pose (``bytemini.ACTION_STATE_PAIRS``);
            empty: every action entry is absolute. Every network still reads and writes raw
            (absolute) chunks; the offset is added and removed inside.
        relative_to (str): ``"command"`` (the previous commanded pose, read from
            ``("observation", "last_action")``), ``"measured"`` (the measured pose) or ``"none"``.
        critic_init_value (float or None): initial value of the chunk critics' distributions
            (``MLPChunkCritic(init_value=...)``); ``None``: PyTorch's default init.
        command_features (bool): whether the networks also read the last command relative to the
            measured pose (see ``_Obs``). ``("observation", "last_action")`` is read either way
            (``relative_to="command"`` needs it).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> m = StateMLPModel(state_dim=4, privileged_dim=3, action_dim=2, chunk_len=5, hidden=(16,))
        >>> td = TensorDict({"observation": {"state": torch.randn(7, 4), "privileged": torch.randn(7, 3),
        ...                                  "last_action": torch.randn(7, 2)}}, [7])
        >>> m.policy()(td)["vla_action", "chunk"].shape
        torch.Size([7, 5, 2])
    """

    def __init__(self, *, state_dim: int, privileged_dim: int, action_dim: int, chunk_len: int,
                 hidden=(256, 256), num_atoms: int = 51, num_critics: int = 2, flow_steps: int = 10,
                 noise_bound: float | None = None, actor_scale: float = 3.0, relative_pairs=(),
                 relative_to: str = "command", critic_init_value: float | None = None,
                 command_features: bool = True):
        super().__init__()
        self.kwargs = dict(state_dim=state_dim, privileged_dim=privileged_dim, action_dim=action_dim,
                           chunk_len=chunk_len, hidden=list(hidden), num_atoms=num_atoms,
                           num_critics=num_critics, flow_steps=flow_steps, noise_bound=noise_bound,
                           actor_scale=actor_scale, relative_pairs=[list(map(int, p)) for p in relative_pairs],
                           relative_to=relative_to, critic_init_value=critic_init_value,
                           command_features=bool(command_features))
        obs_dim = _obs_dim(self.kwargs)
        H, A = chunk_len, action_dim
        self.chunk_len, self.action_dim, self.num_atoms = H, A, num_atoms
        self.obs_normalizer = Normalizer(obs_dim)
        self.action_normalizer = Normalizer(action_dim)
        self.offset = _Offset(state_dim, A, relative_pairs, relative_to)
        obs = _Obs(self.obs_normalizer, self.offset, command_features)
        self.chunk_norm = _ChunkNorm(self.offset, self.action_normalizer)
        # flow in normalised units; clip at ±6 std (never binding on real data)
        self.flow = _Flow(obs, MLPChunkFlow(obs_dim, A, H, hidden=hidden, num_steps=flow_steps, low=-6.0, high=6.0),
                          self.action_normalizer, self.offset)
        self.critics = nn.ModuleList(
            _Critic(obs, MLPChunkCritic(obs_dim, A, H, num_atoms=num_atoms, hidden=hidden,
                                       init_value=critic_init_value), self.chunk_norm)
            for _ in range(num_critics)
        )
        self.actor = _Actor(obs, MLPChunkActor(obs_dim, A, H, hidden=hidden), self.action_normalizer, actor_scale,
                            self.offset)
        self.noise_predictor = _NoisePredictor(obs, obs_dim, H, A, hidden, noise_bound)
        self.noise_critic = _NoiseCritic(obs, obs_dim, H, A, hidden, num_atoms)

    # -- the GRRLModel interface ------------------------------------------------------
    def fit_normalizers(self, *, state: Tensor, privileged: Tensor, last_action: Tensor, action: Tensor,
                        pad: Tensor | None = None) -> "StateMLPModel":
        """Observation stats from ``[N, *]`` rows; action stats from ``action`` ``[N, A]`` or chunks
        ``[N, H, A]`` (``pad`` ``[N, H]`` True = padded step), relative to each row's offset."""
        self.obs_normalizer.fit(self.flow.obs.features(state, privileged, last_action))
        offset = self.offset(state, last_action)
        rel = action - (offset if action.dim() == 3 else offset[..., 0, :])
        self.action_normalizer.fit(rel, None if pad is None else ~pad)
        return self

    def freeze_backbone(self, frozen: bool = True) -> "StateMLPModel":
        return self  # no shared backbone: the critic heads are the whole critic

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

    @torch.no_grad()
    def load_qvalue_params(self, stacked_params) -> "StateMLPModel":
        for i, net in enumerate(self.qvalue_networks()):
            stacked_params[i].detach().to_module(net, inplace=True)
        return self

    def actor_network(self) -> TensorDictModule:
        return TensorDictModule(self.actor, OBS_KEYS, [CHUNK])

    def noise_predictor_network(self) -> TensorDictModule:
        return TensorDictModule(self.noise_predictor, OBS_KEYS, ["noise"])

    def noise_critic_network(self) -> TensorDictModule:
        return TensorDictModule(self.noise_critic, [*OBS_KEYS, "noise"], ["noise_value_logits"])

    def steered_policy(self):
        from tensordict.nn import TensorDictSequential

        return TensorDictSequential(self.noise_predictor_network(), self.policy())

    # -- checkpoints ------------------------------------------------------------------
    def save(self, path) -> Path:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        torch.save({"kind": "mlp", "kwargs": self.kwargs, "state_dict": self.state_dict()}, tmp)
        os.replace(tmp, path)
        return path


def build_model(cfg, *, state_dim: int, privileged_dim: int, action_dim: int, cameras=(), image_size=(64, 64),
                instructions=()):
    """The model named by ``cfg.model.kind`` (``mlp`` or ``grrl``), sized from the env."""
    m = cfg.model
    if m.kind == "mlp":
        return StateMLPModel(state_dim=state_dim, privileged_dim=privileged_dim, action_dim=action_dim,
                             chunk_len=cfg.chunk_len, hidden=tuple(m.hidden), num_atoms=cfg.num_atoms,
                             num_critics=2, flow_steps=m.flow_steps, noise_bound=m.noise_bound,
                             actor_scale=m.actor_scale, relative_pairs=_relative_pairs(),
                             relative_to=m.relative_actions,
                             critic_init_value=m.get("critic_init_value"),
                             command_features=m.get("command_features", True))
    config = GRRLConfig(state_dim=state_dim, action_dim=action_dim, chunk_len=cfg.chunk_len,
                        cameras=tuple(cameras), image_size=tuple(image_size), d_model=m.d_model,
                        num_heads=m.num_heads, backbone_layers=m.backbone_layers, mlp_ratio=m.mlp_ratio,
                        num_atoms=cfg.num_atoms, flow_steps=m.flow_steps, flow_space="normalized",
                        noise_bound=m.noise_bound, max_instruction_len=m.max_instruction_len)
    tokenizer = WordTokenizer.build(list(instructions) or ["lace the shoe"], max_len=m.max_instruction_len)
    return GRRLModel(config, tokenizer)


def _obs_dim(kwargs: dict) -> int:
    """Width of the observation vector of a StateMLPModel built with ``kwargs``."""
    command = kwargs["action_dim"] if kwargs.get("command_features", True) else 0
    return kwargs["state_dim"] + kwargs["privileged_dim"] + command


def _relative_pairs() -> tuple:
    """The robot's (action, state) pose pairs: the offset and the command features use them."""
    from bytemini import ACTION_STATE_PAIRS

    return ACTION_STATE_PAIRS


def episode_chunks(action: Tensor, episode: Tensor, horizon: int) -> tuple[Tensor, Tensor]:
    """``(chunks [N, H, A], pad [N, H])`` of rows stored episode by episode: ``a[t:t+H]`` cut at the
    episode end and padded by repeating its last action (the samplers' convention)."""
    n = action.shape[0]
    idx = torch.arange(n).unsqueeze(-1) + torch.arange(horizon)
    # last row of each row's episode: episodes are contiguous runs of equal ids
    change = torch.ones(n, dtype=torch.bool)
    change[:-1] = episode[1:] != episode[:-1]
    last = torch.flip(torch.cummin(torch.flip(torch.where(change, torch.arange(n), n), [0]), 0).values, [0])
    pad = idx > last.unsqueeze(-1)
    return action[torch.minimum(idx, last.unsqueeze(-1))], pad


def fit_model_normalizers(model, data, keep: Tensor | None = None) -> None:
    """Fit the normalisers on a TED TensorDict of demonstration rows stored episode by episode
    (``"episode"`` ids), using the rows where ``keep`` is True (all by default). The MLP model's
    action statistics are those of whole chunks, relative to each row's measured pose."""
    keep = torch.ones(data.shape[0], dtype=torch.bool) if keep is None else keep
    state = data["observation", "state"][keep]
    if isinstance(model, StateMLPModel):
        chunks, pad = episode_chunks(data["action"], data["episode"], model.chunk_len)
        model.fit_normalizers(state=state, privileged=data["observation", "privileged"][keep],
                              last_action=data[OBS_KEYS[2]][keep], action=chunks[keep], pad=pad[keep])
    else:
        model.fit_normalizers(state=state, action=data["action"][keep])


def save_model(model, path) -> Path:
    return model.save(path)


def load_model(path, map_location=None):
    """Rebuild a model written by :func:`save_model` (either kind)."""
    blob = torch.load(path, map_location=map_location, weights_only=False)
    if isinstance(blob, dict) and blob.get("kind") == "mlp":
        model = StateMLPModel(**blob["kwargs"])
        model.load_state_dict(blob["state_dict"])
        return model
    return GRRLModel.load(path, map_location=map_location)


# -- ablation baselines of the progress model (state-only preset) ----------------------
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


def baseline_models(model: "StateMLPModel"):
    """``(regression, scalar critic, scalar actor)`` TensorDict modules sharing ``model``'s normalisers."""
    from torchrl_grrl.data.progress_baselines import RegressionProgressModel, ScalarChunkCritic

    k = model.kwargs
    obs_dim = _obs_dim(k)
    hidden = tuple(k["hidden"])
    obs = _Obs(model.obs_normalizer, model.offset, k.get("command_features", True))
    reg = TensorDictModule(_ConcatRegression(obs, RegressionProgressModel(obs_dim, hidden=hidden)),
                           OBS_KEYS, ["progress_regression"])
    scalar = TensorDictModule(
        _ConcatScalarCritic(obs, model.chunk_norm,
                            ScalarChunkCritic(obs_dim, k["action_dim"], k["chunk_len"], hidden=hidden)),
        [*OBS_KEYS, CHUNK], ["state_action_value"])
    actor = TensorDictModule(
        _Actor(obs, MLPChunkActor(obs_dim, k["action_dim"], k["chunk_len"], hidden=hidden),
               model.action_normalizer, k["actor_scale"], model.offset), OBS_KEYS, [CHUNK])
    return reg, scalar, actor


class _ZeroNoise(nn.Module):
    def __init__(self, horizon: int, action_dim: int):
        super().__init__()
        self.shape = (horizon, action_dim)

    def forward(self, state: Tensor) -> Tensor:
        return state.new_zeros(*state.shape[:-1], *self.shape)


def offline_policy(model, *, noise: str):
    """The flow policy for rollouts: ``noise="zero"`` integrates from ε = 0 (the prior's mode, what the
    steering agent starts from), ``"sample"`` lets the executor draw ε ~ N(0, I) per chunk."""
    from tensordict.nn import TensorDictSequential

    policy = model.policy()
    if noise == "sample":
        return policy
    H = model.chunk_len if isinstance(model, StateMLPModel) else model.config.chunk_len
    A = model.action_dim if isinstance(model, StateMLPModel) else model.config.action_dim
    zero = TensorDictModule(_ZeroNoise(H, A), [("observation", "state")], ["noise"])
    return TensorDictSequential(zero, policy)


def with_instructions(module, instructions):
    """``module`` preceded by the library's :class:`~torchrl_grrl.data.AttachInstruction` (per-episode text
    looked up by ``"episode"``), for models that read ``language_instruction`` (GRRLModel) on dataset rows."""
    from tensordict.nn import TensorDictModuleBase

    from torchrl_grrl.data import AttachInstruction

    attach = AttachInstruction(instructions)

    class WithInstruction(TensorDictModuleBase):
        def __init__(self):
            super().__init__()
            self.module = module
            self.in_keys = ["episode", *[k for k in module.in_keys if k != "language_instruction"]]
            self.out_keys = list(module.out_keys)

        def forward(self, td):
            return self.module(attach(td))

    return WithInstruction()


def dataset_transform(cfg, ds, *rest):
    """``Compose(AttachInstruction, *rest)`` for models that read the instruction, else ``Compose(*rest)``."""
    from torchrl.envs.transforms import Compose

    from torchrl_grrl.data import AttachInstruction

    parts = [t for t in rest if t is not None]
    if cfg.model.kind == "grrl":
        parts = [AttachInstruction(ds.instructions()), *parts]
    return Compose(*parts) if parts else None
