"""The GR-RL model families (paper Sec. 2): tensor-only models, their TensorDict wrappers, one interface.

* :class:`GRRLModel` -- the paper's mixture-of-transformers; :class:`MLPChunkModel` -- MLPs on state +
  privileged facts. Both implement :class:`ChunkModelFamily` and save one tagged checkpoint format.
"""
from torchrl_grrl.modules.action_expert import ChunkFlowSampler, FlowActionExpert
from torchrl_grrl.modules.actor import ChunkActor
from torchrl_grrl.modules.backbone import BackboneContext, ObservationBackbone
from torchrl_grrl.modules.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_grrl.modules.config import GRRLConfig
from torchrl_grrl.modules.critic import ChunkCritic, ChunkCriticEnsemble
from torchrl_grrl.modules.family import ChunkModelFamily, flow_policy
from torchrl_grrl.modules.heads import full_chunk_head_only, only_full_chunk_head_requested
from torchrl_grrl.modules.mlp_chunk import (MaskedChunkCritic, MLPChunkActor, MLPChunkCritic, MLPChunkFlow,
                                            RegressionProgressModel, ScalarChunkCritic)
from torchrl_grrl.modules.mlp_model import MLPChunkModel
from torchrl_grrl.modules.model import GRRLModel
from torchrl_grrl.modules.noise import NoiseCritic, NoisePredictor
from torchrl_grrl.modules.normalizer import Normalizer
from torchrl_grrl.modules.tokenizer import WordTokenizer
from torchrl_grrl.modules.wrappers import BackboneModule, ExpertModule

__all__ = [
    "BackboneContext",
    "BackboneModule",
    "CheckpointError",
    "ExpertModule",
    "ChunkActor",
    "ChunkCritic",
    "ChunkCriticEnsemble",
    "ChunkFlowSampler",
    "ChunkModelFamily",
    "FlowActionExpert",
    "GRRLConfig",
    "GRRLModel",
    "MaskedChunkCritic",
    "MLPChunkActor",
    "MLPChunkCritic",
    "MLPChunkFlow",
    "MLPChunkModel",
    "NoiseCritic",
    "NoisePredictor",
    "Normalizer",
    "ObservationBackbone",
    "RegressionProgressModel",
    "ScalarChunkCritic",
    "WordTokenizer",
    "flow_policy",
    "full_chunk_head_only",
    "load_checkpoint",
    "only_full_chunk_head_requested",
    "save_checkpoint",
]
