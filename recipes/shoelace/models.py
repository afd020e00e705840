"""The model a run trains: the library model family ``cfg.model.kind`` names, sized from the env.

Both families (:class:`torchrl_grrl.modules.MLPChunkModel` for ``model=mlp``,
:class:`torchrl_grrl.modules.GRRLModel` for ``model=grrl``) implement
:class:`torchrl_grrl.modules.ChunkModelFamily`, so the stages never ask which one they hold. The
robot's facts (the pose entries relative actions are measured from) come from :mod:`bytemini`.
"""
from __future__ import annotations

from torchrl_grrl.modules import GRRLConfig, GRRLModel, load_checkpoint, MLPChunkModel, WordTokenizer
from torchrl_grrl.modules.mlp_model import CHUNK, NORM_CHUNK, OBS_KEYS

__all__ = ["build_model", "model_class", "load_model", "with_instructions", "dataset_transform", "OBS_KEYS", "CHUNK", "NORM_CHUNK"]


def build_model(cfg, *, state_dim: int, privileged_dim: int, action_dim: int, cameras=(), image_size=(64, 64),
                instructions=()):
    """The model named by ``cfg.model.kind`` (``mlp`` or ``grrl``), sized from the env."""
    m = cfg.model
    if model_class(cfg) is MLPChunkModel:
        from bytemini import ACTION_STATE_PAIRS, EGOCENTRIC_POINTS, GOAL_POINTS  # the robot's index facts

        return MLPChunkModel(state_dim=state_dim, privileged_dim=privileged_dim, action_dim=action_dim,
                             chunk_len=cfg.chunk_len, hidden=tuple(m.hidden), num_atoms=cfg.num_atoms,
                             num_critics=2, flow_steps=m.flow_steps, noise_bound=m.noise_bound,
                             actor_scale=m.actor_scale, relative_pairs=ACTION_STATE_PAIRS,
                             relative_to=m.relative_actions,
                             critic_init_value=m.get("critic_init_value"),
                             command_features=m.get("command_features", True),
                             egocentric=EGOCENTRIC_POINTS if m.get("egocentric", False) else ((), ()),
                             egocentric_readers=m.get("egocentric_readers", "all"),
                             goal_points=GOAL_POINTS if m.get("goal_features", False) else (),
                             critic_arch=m.get("critic_arch", "per_head"))
    config = GRRLConfig(state_dim=state_dim, action_dim=action_dim, chunk_len=cfg.chunk_len,
                        cameras=tuple(cameras), image_size=tuple(image_size), d_model=m.d_model,
                        num_heads=m.num_heads, backbone_layers=m.backbone_layers, mlp_ratio=m.mlp_ratio,
                        num_atoms=cfg.num_atoms, flow_steps=m.flow_steps, flow_space="normalized",
                        noise_bound=m.noise_bound, max_instruction_len=m.max_instruction_len)
    tokenizer = WordTokenizer.build(list(instructions) or ["lace the shoe"], max_len=m.max_instruction_len)
    return GRRLModel(config, tokenizer)


def model_class(cfg) -> type:
    """The family class ``cfg.model.kind`` names (for its class-level facts, e.g. ``reads_instruction``)."""
    return MLPChunkModel if cfg.model.kind == "mlp" else GRRLModel


def load_model(path, map_location=None):
    """Rebuild a model saved by ``model.save`` (whichever family wrote the checkpoint)."""
    return load_checkpoint(path, map_location=map_location)


def with_instructions(module, instructions):
    """``module`` preceded by the library's :class:`~torchrl_grrl.data.AttachInstruction` (per-episode text
    looked up by ``"episode"``), for models that read ``language_instruction`` on dataset rows."""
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


def dataset_transform(reads_instruction: bool, ds, *rest):
    """``Compose(AttachInstruction, *rest)`` for models that read the instruction, else ``Compose(*rest)``."""
    from torchrl.envs.transforms import Compose

    from torchrl_grrl.data import AttachInstruction

    parts = [t for t in rest if t is not None]
    if reads_instruction:
        parts = [AttachInstruction(ds.instructions()), *parts]
    return Compose(*parts) if parts else None
