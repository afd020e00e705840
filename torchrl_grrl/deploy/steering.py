"""The latent-noise steering agent of online RL (paper Sec. 3.3).

GR-RL adapts a trained flow policy online without touching it: a noise
predictor ``π_θ'(s)`` chooses the flow's initial noise ``ε``, and RL improves
that choice. The pieces:

* :class:`SteeredFlowPolicy` -- the collector policy: noise predictor ->
  exploration in noise space -> frozen flow policy (which writes the chunk).
  Put it inside a chunk executor (receding horizon, temporal ensembling,
  trajectory optimiser); the executor records the noise, the raw chunk and the
  executed actions.
* :func:`make_steering_losses` -- the three losses wired together: the action
  critic ``Q_φ`` by categorical TD3 (no BC) on the *executed* actions, the
  noise critic ``Q_φ'`` by distillation from ``Q_φ``, the noise predictor by
  the steering loss.
* :class:`SteeringUpdater` -- one update step (and a round of them) that a
  recipe calls, with target updates and the option to train the critics only
  (the paper's critic re-alignment on offline-policy rollouts).
* :class:`SteeringSchedule` -- the cadence: ``updates_per_round`` updates every
  time ``episodes_per_round`` new episodes have been collected (the paper: 50
  updates per 12 episodes).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import Unbounded
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate

from torchrl_grrl.objectives import CategoricalTD3BCLoss, NoiseDistillationLoss, SteeringActorLoss
from torchrl_grrl.value import CategoricalSupport

__all__ = ["SteeredFlowPolicy", "SteeringSchedule", "SteeringUpdater", "make_steering_losses"]


class SteeredFlowPolicy(TensorDictSequential):
    """``[encoder ->] noise predictor -> exploration noise -> frozen flow policy``.

    The predictor writes ``"noise"`` ``[*B, H, A]``; in exploration mode
    (TorchRL's ``ExplorationType.RANDOM``, what collectors use) Gaussian noise of
    scale ``sigma`` is added to it in *noise space* (TorchRL's
    :class:`~torchrl.modules.AdditiveGaussianModule` on the noise key, annealed
    from ``sigma_init`` to ``sigma_end``); the flow policy then integrates from
    that noise to the chunk. A predictor that outputs zeros with ``sigma = 1``
    is exactly the original policy with ``N(0, I)`` noise. Deterministic mode
    (evaluation) uses the predicted noise alone.

    Args:
        noise_predictor (TensorDictModuleBase): reads observations, writes ``"noise"``.
        flow_policy (TensorDictModuleBase): reads observations and ``"noise"``,
            writes the chunk. Frozen: its parameters get ``requires_grad=False``.

    Keyword Args:
        horizon (int), action_dim (int): the noise shape ``[H, A]``.
        sigma_init (float): initial exploration scale. Defaults to 1.0.
        sigma_end (float): final exploration scale. Defaults to 0.3.
        annealing_num_steps (int): frames over which sigma anneals (call
            :meth:`step` with the frames collected). Defaults to 10_000.
        encoder (TensorDictModuleBase, optional): run first, e.g. a backbone whose
            features both the predictor and the flow read (run once per chunk);
            part of the pretrained policy, so frozen like the flow.
        noise_key: defaults to ``"noise"``.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule as Mod
        >>> from torchrl_grrl.modules.mlp_chunk import MLPChunkFlow
        >>> flow = Mod(MLPChunkFlow(3, 2, 4, hidden=(16,)), ["observation", "noise"], [("vla_action", "chunk")])
        >>> predictor = Mod(nn.Sequential(nn.Linear(3, 8), nn.Unflatten(-1, (4, 2))), ["observation"], ["noise"])
        >>> policy = SteeredFlowPolicy(predictor, flow, horizon=4, action_dim=2)
        >>> policy(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))["vla_action", "chunk"].shape
        torch.Size([5, 4, 2])
    """

    def __init__(
        self,
        noise_predictor: TensorDictModuleBase,
        flow_policy: TensorDictModuleBase,
        *,
        horizon: int,
        action_dim: int,
        sigma_init: float = 1.0,
        sigma_end: float = 0.3,
        annealing_num_steps: int = 10_000,
        encoder: TensorDictModuleBase | None = None,
        noise_key="noise",
    ) -> None:
        for p in [*flow_policy.parameters(), *(encoder.parameters() if encoder is not None else ())]:
            p.requires_grad_(False)
        exploration = AdditiveGaussianModule(
            Unbounded((horizon, action_dim)),
            sigma_init=float(sigma_init),
            sigma_end=float(sigma_end),
            annealing_num_steps=int(annealing_num_steps),
            action_key=noise_key,
        )
        modules = ([encoder] if encoder is not None else []) + [noise_predictor, exploration, flow_policy]
        super().__init__(*modules)
        self.exploration = exploration

    def step(self, frames: int = 1) -> None:
        """Anneal the exploration scale by ``frames`` collected frames."""
        self.exploration.step(frames)


@dataclass
class SteeringSchedule:
    """The paper's cadence: ``updates_per_round`` updates per ``episodes_per_round`` new episodes.

    Args:
        episodes_per_round (int): episodes collected between rounds (paper: 12).
        updates_per_round (int): gradient updates per round (paper: 50).
    """

    episodes_per_round: int = 12
    updates_per_round: int = 50

    def __post_init__(self):
        if self.episodes_per_round < 1 or self.updates_per_round < 0:
            raise ValueError(
                "SteeringSchedule: episodes_per_round must be >= 1 and updates_per_round >= 0, "
                f"got {self.episodes_per_round} and {self.updates_per_round}."
            )

    @property
    def update_to_data(self) -> float:
        """Updates per collected episode."""
        return self.updates_per_round / self.episodes_per_round

    def rounds_due(self, episodes_seen: int, rounds_done: int) -> int:
        """How many rounds of updates the episodes seen so far call for."""
        return max(0, episodes_seen // self.episodes_per_round - rounds_done)


def make_steering_losses(
    *,
    flow_policy: TensorDictModuleBase,
    noise_predictor: TensorDictModuleBase,
    noise_critic: TensorDictModuleBase,
    qvalue_network: TensorDictModuleBase | list[TensorDictModuleBase],
    num_qvalue_nets: int = 2,
    support: CategoricalSupport | None = None,
    gamma: float = 0.99,
    bootstrap: str = "actor",
    target_ensemble: str = "min",
    policy_noise: float = 0.0,
    noise_clip: float = 0.5,
    gaussian_prob: float = 0.5,
    penalty_coef: float = 1.0,
    trust_region: str = "norm",
    noise_scale: float = 1.0,
    beta: float | None = None,
    encoder: TensorDictModuleBase | None = None,
) -> tuple[CategoricalTD3BCLoss, NoiseDistillationLoss, SteeringActorLoss]:
    """The action-critic, noise-critic and noise-predictor losses of online steering.

    The TD3 target actor is the steered policy itself (noise predictor ->
    flow, deterministic), so ``Q_φ`` evaluates the policy being improved; the
    distillation reads the TD3 loss's trained ensemble (reduced by ``target_ensemble``).
    ``policy_noise`` defaults to 0: exploration happens in noise space, and
    target smoothing in action space would evaluate actions the steered
    policy cannot produce.

    ``qvalue_network`` is a *trained* critic (the offline progress model whose
    values steering starts from), so its weights are kept: one module is
    copied into every ensemble member and target
    (``CategoricalTD3BCLoss(ensemble_init="copy")``; the copies start and, on
    the same batches, stay identical), a list of critics (e.g.
    ``GRRLModel.qvalue_networks()``) is stacked with each member's own weights.
    The distillation reads the same stacked parameters.

    ``bootstrap`` (``"actor"``: the steered policy's chunk, the paper's TD3;
    ``"data"``: the executed next chunk, SARSA-style) and ``target_ensemble``
    (``"min"``: lowest-mean member, the paper's; ``"mean"``: the members'
    mixture, used by both the TD3 target and the distillation target) are
    passed to :class:`~torchrl_grrl.objectives.CategoricalTD3BCLoss` (and
    ``target_ensemble`` to :class:`~torchrl_grrl.objectives.NoiseDistillationLoss`).
    ``penalty_coef``, ``trust_region``, ``noise_scale`` and ``beta`` size the
    steering loss's noise-space trust region
    (:class:`~torchrl_grrl.objectives.SteeringActorLoss`; pass the exploration
    scale whose rollouts succeed as ``noise_scale``).

    ``encoder`` (as in :class:`SteeredFlowPolicy`: features the predictor, the
    flow and the noise critic read) is frozen, and every loss runs it first, so
    that batches carry only what the rollouts recorded (the distillation and
    the steering terms compute it once per module they call: the price of
    keeping the three losses independent).

    Returns:
        ``(qvalue_loss, distillation_loss, steering_loss)``.
    """
    support = support if support is not None else CategoricalSupport()
    kwargs = dict(v_min=support.v_min, v_max=support.v_max, num_atoms=support.num_atoms)
    if encoder is not None:
        for p in encoder.parameters():
            p.requires_grad_(False)

    def encoded(module: TensorDictModuleBase) -> TensorDictModuleBase:
        return module if encoder is None else TensorDictSequential(encoder, module)

    steered = TensorDictSequential(*([encoder] if encoder is not None else []), noise_predictor, flow_policy)
    qvalue_loss = CategoricalTD3BCLoss(
        steered,
        qvalue_network,
        num_qvalue_nets=num_qvalue_nets,
        ensemble_init="copy",  # a trained critic: never re-sampled
        gamma=gamma,
        bootstrap=bootstrap,
        target_ensemble=target_ensemble,
        alpha=None,
        policy_noise=policy_noise,
        noise_clip=noise_clip,
        delay_actor=False,
        **kwargs,
    )
    if isinstance(qvalue_network, (list, tuple)):
        num_qvalue_nets = len(qvalue_network)
    distillation = NoiseDistillationLoss(
        encoded(noise_critic),
        qvalue_network[0] if isinstance(qvalue_network, (list, tuple)) else qvalue_network,
        encoded(flow_policy),
        encoded(noise_predictor),
        qvalue_params=qvalue_loss.qvalue_network_params,
        target_ensemble=target_ensemble,
        gaussian_prob=gaussian_prob,
        **kwargs,
    )
    steering = SteeringActorLoss(encoded(noise_predictor), encoded(noise_critic), penalty_coef=penalty_coef,
                                 trust_region=trust_region,
                                 noise_scale=noise_scale, beta=beta, **kwargs)
    return qvalue_loss, distillation, steering


def _trainable(params) -> list[torch.Tensor]:
    return [p for p in params if p.requires_grad]


class SteeringUpdater:
    """One update of online steering: ``Q_φ``, then ``Q_φ'``, then ``π_θ'``, then targets.

    Args:
        qvalue_loss (CategoricalTD3BCLoss): the action critic's TD3 loss (its
            ``loss_actor`` is not used: the predictor is trained by ``steering``).
        distillation (NoiseDistillationLoss): the noise critic's loss.
        steering (SteeringActorLoss): the noise predictor's loss.

    Keyword Args:
        lr (float): Adam learning rate of the three optimisers. Defaults to 3e-4.
        tau (float): soft target update rate. Defaults to 0.005.
        actor_delay (int): update the predictor every ``actor_delay`` critic
            updates (TD3's delayed policy update). Defaults to 1.
        grad_clip (float, optional): global norm clip per optimiser.

    Batches are ``[slices, time]`` samples whose chunk key holds the
    *executed* actions (``ActionChunkTransform`` over ``"action"`` of rollouts
    recorded by a chunk executor); the distillation and steering terms use
    their valid states (``("collector", "mask")`` honoured).
    """

    def __init__(
        self,
        qvalue_loss: CategoricalTD3BCLoss,
        distillation: NoiseDistillationLoss,
        steering: SteeringActorLoss,
        *,
        lr: float = 3e-4,
        tau: float = 0.005,
        actor_delay: int = 1,
        grad_clip: float | None = None,
    ) -> None:
        if actor_delay < 1:
            raise ValueError(f"SteeringUpdater: actor_delay must be >= 1, got {actor_delay}.")
        self.qvalue_loss, self.distillation, self.steering = qvalue_loss, distillation, steering
        self.critic_params = _trainable(qvalue_loss.qvalue_network_params.values(True, True))
        self.noise_critic_params = _trainable(distillation.parameters())
        self.predictor_params = _trainable(steering.parameters())
        if not (self.critic_params and self.noise_critic_params and self.predictor_params):
            raise ValueError("SteeringUpdater: a loss has no trainable parameters (all frozen?).")
        self.critic_optim = torch.optim.Adam(self.critic_params, lr=lr)
        self.noise_critic_optim = torch.optim.Adam(self.noise_critic_params, lr=lr)
        self.predictor_optim = torch.optim.Adam(self.predictor_params, lr=lr)
        self.target_updater = SoftUpdate(qvalue_loss, tau=tau)
        self.actor_delay = actor_delay
        self.grad_clip = grad_clip
        self.num_updates = 0

    def _apply(self, optim, params, loss):
        optim.zero_grad(set_to_none=True)
        loss.backward()
        if self.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
        optim.step()

    def _states(self, batch: TensorDictBase) -> TensorDictBase:
        flat = batch.reshape(-1)
        mask = flat.get(("collector", "mask"), default=None)
        if mask is not None:
            flat = flat[mask.reshape(flat.shape[0], -1)[:, 0].bool()]
        return flat.exclude("next")

    def step(self, batch: TensorDictBase, *, update_actor: bool = True, critic_target: str = "td") -> TensorDict:
        """One update on ``batch``; ``update_actor=False`` trains the two critics only.

        ``critic_target="td"`` trains the action critic on its temporal-difference target
        (:meth:`~torchrl_grrl.objectives.CategoricalTD3BCLoss.qvalue_loss`); ``"return"`` regresses it on
        the batch's own Monte-Carlo return (``return_to_go``,
        :meth:`~torchrl_grrl.objectives.CategoricalTD3BCLoss.return_loss`): for re-alignment on complete
        rollouts, where the outcome is known and a sparse reward would take many TD backups to arrive.
        """
        if critic_target == "td":
            loss_q, info = self.qvalue_loss.qvalue_loss(batch)
        elif critic_target == "return":
            loss_q, info = self.qvalue_loss.return_loss(batch)
        else:
            raise ValueError(f"SteeringUpdater.step: critic_target must be 'td' or 'return', got {critic_target!r}.")
        self._apply(self.critic_optim, self.critic_params, loss_q)
        states = self._states(batch)
        distill = self.distillation(states)
        self._apply(self.noise_critic_optim, self.noise_critic_params, distill["loss_noise_qvalue"])
        metrics = {
            "loss_qvalue": loss_q.detach(),
            "value_mean": info["value_mean"],
            "target_mean": info["target_mean"],
            "loss_noise_qvalue": distill["loss_noise_qvalue"].detach(),
        }
        if update_actor and self.num_updates % self.actor_delay == 0:
            steer = self.steering(states)
            self._apply(self.predictor_optim, self.predictor_params, steer["loss_steering"])
            metrics.update(
                loss_steering=steer["loss_steering"].detach(),
                noise_value=steer["noise_value"],
                half_sq_norm=steer["half_sq_norm"],
                abs_max_noise=steer["abs_max_noise"],
            )
        self.target_updater.step()
        self.num_updates += 1
        return TensorDict(metrics)

    @torch.no_grad()
    def critic_loss(self, batches) -> float:
        """The action critic's loss (``loss_qvalue``, against its current targets) averaged over ``batches``,
        without updating anything: the re-alignment check on held-out rollouts."""
        batches = list(batches)
        if not batches:
            raise ValueError("SteeringUpdater.critic_loss: no batches to evaluate.")
        return float(sum(float(self.qvalue_loss.qvalue_loss(b)[0]) for b in batches) / len(batches))

    @torch.no_grad()
    def critic_return_error(self, batches) -> dict[str, float]:
        """The action critic against the batches' own Monte-Carlo return (``return_to_go``), averaged over
        ``batches``, without updating anything: ``{"loss": cross-entropy to the return's two-hot encoding,
        "value_mae": mean |value - return| over the valid heads}``.

        Unlike :meth:`critic_loss`, whose target moves with the target networks, this target is fixed by
        the data: a before / after comparison measures the critic alone.
        """
        batches = list(batches)
        if not batches:
            raise ValueError("SteeringUpdater.critic_return_error: no batches to evaluate.")
        loss = mae = 0.0
        for b in batches:
            value, info = self.qvalue_loss.return_loss(b)
            _, valid, _ = self.qvalue_loss._layout(b)
            err = (info["pred_value"].mean(0) - info["target_value"]).abs()
            loss += float(value)
            mae += float((err * valid).sum() / valid.sum().clamp_min(1))
        return {"loss": loss / len(batches), "value_mae": mae / len(batches)}

    def state_dict(self) -> dict:
        """What resuming needs: the three losses (weights and targets), the three optimisers, the update count."""
        return {
            "losses": [loss.state_dict() for loss in (self.qvalue_loss, self.distillation, self.steering)],
            "optim": [o.state_dict() for o in (self.critic_optim, self.noise_critic_optim, self.predictor_optim)],
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore :meth:`state_dict` (losses via :func:`~torchrl_grrl.objectives.load_loss_state`)."""
        from torchrl_grrl.objectives import load_loss_state

        for loss, sd in zip((self.qvalue_loss, self.distillation, self.steering), state_dict["losses"]):
            load_loss_state(loss, sd)
        for o, sd in zip((self.critic_optim, self.noise_critic_optim, self.predictor_optim), state_dict["optim"]):
            o.load_state_dict(sd)
        self.num_updates = state_dict["num_updates"]

    def round(self, sample, num_updates: int, *, update_actor: bool = True) -> TensorDict:
        """``num_updates`` steps on batches from ``sample()``; returns the mean metrics."""
        history = [self.step(sample(), update_actor=update_actor) for _ in range(num_updates)]
        if not history:
            return TensorDict({})
        keys = set.intersection(*(set(h.keys()) for h in history))
        return TensorDict({k: torch.stack([h[k] for h in history]).mean() for k in keys})
