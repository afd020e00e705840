"""The GR-RL Mixture-of-Transformers: one backbone, its experts, and the TensorDict networks built from them.

:class:`GRRLModel` owns every part (paper Sec. 2 and 3.3): the shared
observation backbone, the flow-matching action expert ``π_θ``, the chunk
critics ``Q_φ`` (an ensemble, for TD3's twin critics), the deterministic chunk
actor (offline TD3+BC), the noise predictor ``π_θ'`` and the noise critic
``Q_φ'``, plus the tokenizer and the state/action normalisers. Its methods
build the TensorDict networks the losses take; they share the model's weights.

Wiring into the losses of :mod:`torchrl_grrl.objectives` (keys only)::

    td3 = CategoricalTD3BCLoss(model.actor_network(), model.qvalue_networks(), ...)
    bc = FlowMatchingChunkLoss(model.velocity_network())
    distill = NoiseDistillationLoss(model.noise_critic_network(), model.qvalue_network(),
                                    model.policy(), model.noise_predictor_network(),
                                    qvalue_params=td3.qvalue_network_params)
    steer = SteeringActorLoss(model.noise_predictor_network(), model.noise_critic_network())
    # collectors: model.policy() (offline) or model.steered_policy() (online)
    # before saving: load_trained_qvalue(td3, model.qvalue_networks())  (torchrl_grrl.objectives)

Pass the critics as a list (:meth:`GRRLModel.qvalue_networks`): TorchRL then
stacks their actual weights, where a single network would be copied and
re-initialised. The critic heads trained by the loss live in its stacked
parameters; the shared backbone stays the model's own (an expanded view).

With a frozen backbone, the cache can be computed once per batch instead of
once per network call: run :meth:`GRRLModel.backbone_module` on the batch and
on its ``"next"`` entry, and hand the expert-only modules
(:meth:`critic_module`, :meth:`actor_module`, ...) to the losses.

Reference: GR-RL, https://arxiv.org/abs/2512.01801 ; GR-3 (the KV-cache expert design), https://arxiv.org/abs/2507.15493 .
"""
from __future__ import annotations

from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from torchrl_grrl.modules.action_expert import ChunkFlowSampler, FlowActionExpert
from torchrl_grrl.modules.actor import ChunkActor
from torchrl_grrl.modules.backbone import ObservationBackbone
from torchrl_grrl.modules.config import GRRLConfig
from torchrl_grrl.modules.critic import ChunkCritic, ChunkCriticEnsemble
from torchrl_grrl.modules.noise import NoiseCritic, NoisePredictor
from torchrl_grrl.modules.normalizer import Normalizer
from torchrl_grrl.modules.tokenizer import WordTokenizer
from torchrl_grrl.modules.wrappers import BackboneModule, ExpertModule

CHUNK = ("vla_action", "chunk")

__all__ = ["GRRLModel"]


class GRRLModel(nn.Module):
    """Every GR-RL network around one shared backbone (a :class:`~torchrl_grrl.modules.family.ChunkModelFamily`).

    Args:
        config (GRRLConfig): sizes (robot facts included).
        tokenizer (WordTokenizer): instruction vocabulary; its ``max_len`` must
            equal ``config.max_instruction_len``.

    Examples:
        >>> import torch
        >>> from tensordict import NonTensorStack, TensorDict
        >>> from torchrl_grrl.modules import GRRLConfig, GRRLModel, WordTokenizer
        >>> cfg = GRRLConfig(state_dim=6, action_dim=3, chunk_len=4, cameras=("head",), image_size=(32, 32),
        ...                  d_model=32, num_atoms=11)
        >>> model = GRRLModel(cfg, WordTokenizer.build(["lace the shoe"], max_len=16))
        >>> td = TensorDict({"observation": {"state": torch.randn(2, 6),
        ...                                  "image": {"head": torch.zeros(2, 3, 32, 32, dtype=torch.uint8)}},
        ...                  "language_instruction": NonTensorStack("lace the shoe", "lace the shoe"),
        ...                  "noise": torch.zeros(2, 4, 3)}, batch_size=[2])
        >>> td = model.policy()(td)
        >>> td["vla_action", "chunk"].shape
        torch.Size([2, 4, 3])
        >>> model.qvalue_network()(td)["state_action_value_logits"].shape
        torch.Size([2, 4, 11])
    """

    checkpoint_tag = "torchrl_grrl.GRRLModel"
    #: the networks read ``"language_instruction"``
    reads_instruction = True

    def __init__(self, config: GRRLConfig, tokenizer: WordTokenizer) -> None:
        super().__init__()
        if tokenizer.max_len != config.max_instruction_len:
            raise ValueError(
                f"GRRLModel: tokenizer.max_len={tokenizer.max_len} must equal config.max_instruction_len="
                f"{config.max_instruction_len}."
            )
        self.config = config
        self.tokenizer = tokenizer
        self.state_normalizer = Normalizer(config.state_dim, min_std=config.min_std)
        self.action_normalizer = Normalizer(config.action_dim, min_std=config.min_std)
        self.backbone = ObservationBackbone(config, len(tokenizer), state_normalizer=self.state_normalizer)
        self.action_expert = FlowActionExpert(config, action_normalizer=self.action_normalizer)
        self.critics = nn.ModuleList(
            ChunkCritic(config, action_normalizer=self.action_normalizer) for _ in range(config.num_critics)
        )
        self.actor = ChunkActor(config, action_normalizer=self.action_normalizer)
        self.noise_predictor = NoisePredictor(config)
        self.noise_critic = NoiseCritic(config)

    @property
    def chunk_len(self) -> int:
        """``H``, the action-chunk length."""
        return self.config.chunk_len

    @property
    def action_dim(self) -> int:
        """Per-step action size ``A``."""
        return self.config.action_dim

    # -- data-dependent state ---------------------------------------------------
    def fit_normalizers(
        self,
        *,
        state: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
        action_mask: torch.Tensor | None = None,
    ) -> GRRLModel:
        """Fit the state normaliser on ``state [..., S]`` and the action one on ``action [..., A]``.

        ``action`` may be per-step actions or chunks ``[..., H, A]``; ``action_mask``
        (True = valid, e.g. ``~action_is_pad``) drops padded steps.
        """
        if state is not None:
            self.state_normalizer.fit(state)
        if action is not None:
            self.action_normalizer.fit(action, action_mask)
        return self

    def fit_normalizers_to_rows(self, rows, keep: torch.Tensor | None = None) -> GRRLModel:
        """Fit the normalisers on dataset rows ``[N]`` (``("observation", "state")``, ``"action"``),
        using those where ``keep`` is True (all by default)."""
        keep = torch.ones(rows.shape[0], dtype=torch.bool) if keep is None else keep
        return self.fit_normalizers(state=rows["observation", "state"][keep], action=rows["action"][keep])

    def freeze_backbone(self, frozen: bool = True) -> GRRLModel:
        """Freeze (or unfreeze) the shared backbone; the experts stay trainable."""
        self.backbone.freeze(frozen)
        return self

    def critic_shared_parameters(self) -> list[nn.Parameter]:
        """The backbone's parameters: every critic reads them, so they train with the critics (a loss's
        stacked critic parameters hold them as an expanded view, not as leaves)."""
        return list(self.backbone.parameters())

    def progress_baselines(self):
        """``None``: this family has no ablation baselines of the progress model."""
        return None

    def parameter_counts(self) -> dict[str, int]:
        """Trainable-size count per part (shared normalisers hold buffers only)."""
        parts = {
            "backbone": self.backbone,
            "action_expert": self.action_expert,
            "critic (each)": self.critics[0],
            "actor": self.actor,
            "noise_predictor": self.noise_predictor,
            "noise_critic": self.noise_critic,
        }
        counts = {name: sum(p.numel() for p in part.parameters()) for name, part in parts.items()}
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts

    # -- TensorDict modules (run the backbone once, feed several experts) -----
    def backbone_module(self) -> BackboneModule:
        """Observations -> ``("backbone", "keys" | "values" | "mask")``."""
        return BackboneModule(self.backbone, self.tokenizer)

    def flow_policy_module(self, num_steps: int | None = None) -> ExpertModule:
        """Cache + ``"noise"`` (missing: ``N(0, I)``) -> ``("vla_action", "chunk")``; ``num_steps`` defaults
        to ``config.flow_steps``."""
        return ExpertModule(ChunkFlowSampler(self.action_expert, num_steps=num_steps), inputs={"noise": "noise"},
                            output=("action", CHUNK), optional=["noise"])

    def velocity_module(self) -> ExpertModule:
        """Cache + ``("flow", "noisy_chunk" | "time")`` -> ``("flow", "velocity")``."""
        return ExpertModule(self.action_expert, inputs={"noisy_chunk": ("flow", "noisy_chunk"), "time": ("flow", "time")},
                            output=("velocity", ("flow", "velocity")))

    def chunk_normalizer_module(
        self,
        in_key=("vla_action", "chunk"),
        out_key=("vla_action", "normalized_chunk"),
    ) -> TensorDictModule:
        """Writes the normalised chunk, the BC target when ``config.flow_space == "normalized"``.

        Apply it to the data and point the loss at it, e.g.
        ``FlowMatchingChunkLoss(model.velocity_network()).set_keys(action=("vla_action", "normalized_chunk"))``.
        """
        return TensorDictModule(self.action_normalizer, in_keys=[in_key], out_keys=[out_key])

    def critic_module(self, index: int = 0) -> ExpertModule:
        """Cache + chunk -> ``"state_action_value_logits"`` of critic ``index``."""
        return ExpertModule(self.critics[index], inputs={"action": CHUNK},
                            output=("value_logits", "state_action_value_logits"))

    def actor_module(self) -> ExpertModule:
        """Cache -> ``("vla_action", "chunk")`` (the TD3+BC actor)."""
        return ExpertModule(self.actor, output=("action", CHUNK))

    def noise_predictor_module(self) -> ExpertModule:
        """Cache -> ``"noise"``."""
        return ExpertModule(self.noise_predictor, output=("noise", "noise"))

    def noise_critic_module(self) -> ExpertModule:
        """Cache + ``"noise"`` -> ``"noise_value_logits"``."""
        return ExpertModule(self.noise_critic, inputs={"noise": "noise"}, output=("value_logits", "noise_value_logits"))

    def critic_ensemble(self) -> ChunkCriticEnsemble:
        """All critics in one vmapped tensor-only call (logits ``[E, *B, H, num_atoms]``)."""
        return ChunkCriticEnsemble(list(self.critics))

    # -- self-contained networks for the losses and the collectors ---------------
    def _network(self, *experts) -> TensorDictSequential:
        # The cache stays internal: rollouts and losses see only the experts' outputs.
        outputs = [key for expert in experts for key in expert.out_keys]
        return TensorDictSequential(self.backbone_module(), *experts, selected_out_keys=outputs)

    def policy(self, num_steps: int | None = None) -> TensorDictSequential:
        """The flow policy ``π_θ``: observations + ``"noise"`` (optional) -> chunk."""
        return self._network(self.flow_policy_module(num_steps))

    def velocity_network(self) -> TensorDictSequential:
        """The flow velocity operator for the BC loss (shares the policy's weights)."""
        return self._network(self.velocity_module())

    def qvalue_network(self, index: int = 0) -> TensorDictSequential:
        """Critic ``index``: observations + chunk -> logits ``[*B, H, num_atoms]``."""
        return self._network(self.critic_module(index))

    def qvalue_networks(self) -> list[TensorDictSequential]:
        """All critics, to pass as a list to a TorchRL loss: its ensemble then stacks
        the members' actual weights (a single network would be copied and re-initialised)."""
        return [self.qvalue_network(i) for i in range(len(self.critics))]

    def actor_network(self) -> TensorDictSequential:
        """The deterministic chunk actor of TD3+BC."""
        return self._network(self.actor_module())

    def noise_predictor_network(self) -> TensorDictSequential:
        """``π_θ'``: observations -> ``"noise"``."""
        return self._network(self.noise_predictor_module())

    def noise_critic_network(self) -> TensorDictSequential:
        """``Q_φ'``: observations + ``"noise"`` -> ``"noise_value_logits"``."""
        return self._network(self.noise_critic_module())

    def steered_policy(self, num_steps: int | None = None) -> TensorDictSequential:
        """``π_θ(· | ε = π_θ'(s))``: the noise predictor picks the flow's noise; one backbone pass for both."""
        return self._network(self.noise_predictor_module(), self.flow_policy_module(num_steps))

    # -- checkpoints --------------------------------------------------------------
    def checkpoint_init(self) -> dict:
        """What :meth:`from_checkpoint_init` needs to rebuild the model (the config and the vocabulary)."""
        return {"config": self.config.to_dict(), "tokenizer": self.tokenizer.state_dict()}

    @classmethod
    def from_checkpoint_init(cls, init: dict) -> GRRLModel:
        return cls(GRRLConfig.from_dict(init["config"]), WordTokenizer.from_state_dict(init["tokenizer"]))

    @staticmethod
    def checkpoint_diff(expected: GRRLConfig, init: dict) -> dict[str, tuple]:
        """Fields of ``expected`` that differ from the saved config."""
        return expected.diff(GRRLConfig.from_dict(init["config"]))

    def save(self, path: str | Path) -> Path:
        """Write a self-contained checkpoint atomically; see :func:`~torchrl_grrl.modules.checkpoint.save_checkpoint`."""
        from torchrl_grrl.modules.checkpoint import save_checkpoint

        return save_checkpoint(self, path)

    @classmethod
    def load(cls, path: str | Path, *, expected_config: GRRLConfig | None = None, map_location=None) -> GRRLModel:
        """Rebuild a model from :meth:`save`; see :func:`~torchrl_grrl.modules.checkpoint.load_checkpoint`."""
        from torchrl_grrl.modules.checkpoint import load_checkpoint

        return load_checkpoint(path, family=cls, expected_config=expected_config, map_location=map_location)
