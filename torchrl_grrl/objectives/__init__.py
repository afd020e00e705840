"""GR-RL losses as TorchRL LossModules, one per file."""
from torchrl_grrl.objectives.categorical_td3bc import CategoricalTD3BCLoss
from torchrl_grrl.objectives.flow_bc import FlowMatchingChunkLoss
from torchrl_grrl.objectives.noise_distillation import NoiseDistillationLoss
from torchrl_grrl.objectives.steering import SteeringActorLoss
from torchrl_grrl.objectives.td3_update import td3_update_step
from torchrl_grrl.objectives.trained import load_loss_state, load_trained_qvalue

__all__ = ["CategoricalTD3BCLoss", "FlowMatchingChunkLoss", "NoiseDistillationLoss", "SteeringActorLoss",
           "load_loss_state", "load_trained_qvalue", "td3_update_step"]
