"""GR-RL in miniature: demos -> progress critic -> filter -> BC -> steering, on a toy task.

The task: a state ``s ~ N(0, I_2)``; an episode is one chunk of ``H`` steps of
1-D actions; it succeeds (reward 1 at the last step) when the mean action has
the sign of ``s_0`` and magnitude above 0.3. The "teleoperator" commits to the
wrong side in a fraction of its demonstrations, so plain BC learns a bimodal
policy. The stages use the library's public losses only:

1. BC on all demos (:class:`FlowMatchingChunkLoss`);
2. a categorical progress critic by offline TD3+BC (:class:`CategoricalTD3BCLoss`);
3. filtered BC: demos whose progress ``ρ`` at the first step falls below 0.5 are dropped;
4. online-style steering of the all-data BC policy's noise
   (:class:`NoiseDistillationLoss` + :class:`SteeringActorLoss`).

    python -m recipes.toy_pipeline [--demos 2048] [--wrong 0.4] [--seed 0]

Prints the success rate of each policy and ends with one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("RL_WARNINGS", "False")

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule as Mod
from torch import nn
from torchrl.envs.transforms import ActionChunkTransform
from torchrl.objectives import SoftUpdate

from torchrl_grrl.modules.mlp_chunk import MLPChunkActor, MLPChunkCritic, MLPChunkFlow
from torchrl_grrl.objectives import (
    CategoricalTD3BCLoss,
    FlowMatchingChunkLoss,
    NoiseDistillationLoss,
    SteeringActorLoss,
    load_trained_qvalue,
)

H, STATE = 4, 2
OBS = STATE + H  # state + one-hot step index
CHUNK = ("vla_action", "chunk")


def observe(state: torch.Tensor, step: int) -> torch.Tensor:
    return torch.cat([state, nn.functional.one_hot(torch.full(state.shape[:-1], step), H).float()], -1)


def success(state: torch.Tensor, chunk: torch.Tensor) -> torch.Tensor:
    return (chunk.mean((-2, -1)) * state[..., 0].sign()) > 0.3


def collect_demos(n: int, wrong: float, g: torch.Generator) -> TensorDict:
    """Teleoperated episodes in TED layout [n, H]; a fraction commits to the wrong side."""
    state = torch.randn(n, STATE, generator=g)
    side = state[:, 0].sign() * torch.where(torch.rand(n, generator=g) < wrong, -1.0, 1.0)
    actions = (0.6 * side.view(n, 1, 1) + 0.1 * torch.randn(n, H, 1, generator=g)).clamp(-1, 1)
    # the final next-observation repeats the last step's index (the episode has ended)
    obs = torch.stack([observe(state, min(t, H - 1)) for t in range(H + 1)], 1)
    ok = success(state, actions)
    reward = torch.zeros(n, H, 1)
    reward[:, -1, 0] = ok.float()
    done = torch.zeros(n, H, 1, dtype=torch.bool)
    done[:, -1] = True
    td = TensorDict(
        {
            "observation": obs[:, :-1],
            "action": actions,
            "next": {"observation": obs[:, 1:], "reward": reward, "done": done, "terminated": done.clone()},
        },
        [n, H],
    )
    return ActionChunkTransform(H)(td)


def flow_modules(hidden):
    flow = MLPChunkFlow(OBS, 1, H, hidden=hidden)
    policy = Mod(flow, ["observation", "noise"], [CHUNK])
    velocity = Mod(flow, ["observation", ("flow", "noisy_chunk"), ("flow", "time")], [("flow", "velocity")], method="velocity")
    return flow, policy, velocity


def train_bc(first_steps: TensorDict, steps: int, g: torch.Generator, hidden) -> Mod:
    flow, policy, velocity = flow_modules(hidden)
    loss = FlowMatchingChunkLoss(velocity)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(steps):
        batch = first_steps[torch.randint(0, first_steps.shape[0], (256,), generator=g)]
        optim.zero_grad()
        loss(batch)["loss_flow"].backward()
        optim.step()
    for p in flow.parameters():
        p.requires_grad_(False)
    return policy


def train_critic(demos: TensorDict, steps: int, g: torch.Generator, hidden):
    actor = Mod(MLPChunkActor(OBS, 1, H, hidden=hidden), ["observation"], [CHUNK])
    critic = Mod(MLPChunkCritic(OBS, 1, H, hidden=hidden), ["observation", CHUNK], ["state_action_value_logits"])
    loss = CategoricalTD3BCLoss(actor, critic, gamma=0.95, bounds=(-1.0, 1.0), policy_noise=0.1, noise_clip=0.2)
    updater = SoftUpdate(loss, tau=0.05)
    optim = torch.optim.Adam(loss.parameters(), lr=2e-3)
    for step in range(steps):
        batch = demos[torch.randint(0, demos.shape[0], (64,), generator=g)]
        out = loss(batch)
        optim.zero_grad()
        (out["loss_qvalue"] + (out["loss_actor"] if step % 2 == 0 else 0)).backward()
        optim.step()
        updater.step()
    return loss


def steer(policy: Mod, critic: Mod, support, steps: int, g: torch.Generator, hidden):
    predictor = Mod(
        nn.Sequential(nn.Linear(OBS, hidden[0]), nn.SiLU(), nn.Linear(hidden[0], H), nn.Unflatten(-1, (H, 1))),
        ["observation"],
        ["noise"],
    )
    nn.init.zeros_(predictor.module[2].weight)  # start at the flow's mean noise

    class NoiseCritic(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(OBS + H, hidden[0]), nn.SiLU(), nn.Linear(hidden[0], hidden[0]),
                                     nn.SiLU(), nn.Linear(hidden[0], support.num_atoms))

        def forward(self, obs, noise):
            return self.net(torch.cat([obs, noise.flatten(-2)], -1))

    noise_critic = Mod(NoiseCritic(), ["observation", "noise"], ["noise_value_logits"])
    distill = NoiseDistillationLoss(noise_critic, critic, policy, predictor, support=support)
    actor = SteeringActorLoss(predictor, noise_critic, support=support)
    opt_q = torch.optim.Adam(distill.parameters(), lr=3e-3)
    opt_pi = torch.optim.Adam(actor.parameters(), lr=3e-3)
    for _ in range(steps):
        batch = TensorDict({"observation": observe(torch.randn(256, STATE, generator=g), 0)}, [256])
        opt_q.zero_grad()
        distill(batch)["loss_noise_qvalue"].backward()
        opt_q.step()
        opt_pi.zero_grad()
        actor(batch)["loss_steering"].backward()
        opt_pi.step()
    return predictor


@torch.no_grad()
def evaluate(policy: Mod, g: torch.Generator, predictor: Mod | None = None, episodes: int = 2000) -> float:
    state = torch.randn(episodes, STATE, generator=g)
    td = TensorDict({"observation": observe(state, 0)}, [episodes])
    if predictor is not None:
        td = predictor(td)
    chunk = policy(td)[CHUNK]
    return success(state, chunk).float().mean().item()


def main(argv=None):
    parser = argparse.ArgumentParser(description="GR-RL in miniature on a toy chunked task.")
    parser.add_argument("--demos", type=int, default=2048, help="number of teleoperated episodes")
    parser.add_argument("--wrong", type=float, default=0.4, help="fraction of demos that commit to the wrong side")
    parser.add_argument("--bc-steps", type=int, default=800, help="flow-matching BC updates")
    parser.add_argument("--critic-steps", type=int, default=800, help="TD3+BC critic updates")
    parser.add_argument("--steer-steps", type=int, default=300, help="distillation + steering updates")
    parser.add_argument("--hidden", type=int, default=64, help="hidden width of every MLP")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not 0 <= args.wrong < 1:
        parser.error(f"--wrong must be in [0, 1), got {args.wrong}")
    for flag, value in (("--demos", args.demos), ("--hidden", args.hidden)):
        if value < 1:
            parser.error(f"{flag} must be >= 1, got {value}")
    for flag, value in (("--bc-steps", args.bc_steps), ("--critic-steps", args.critic_steps),
                        ("--steer-steps", args.steer_steps)):
        if value < 0:
            parser.error(f"{flag} must be >= 0, got {value}")
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    g = torch.Generator().manual_seed(args.seed)
    hidden = (args.hidden, args.hidden)
    start = time.perf_counter()

    demos = collect_demos(args.demos, args.wrong, g)
    demo_success = demos["next", "reward"][:, -1, 0].mean().item()
    bc_all = train_bc(demos[:, 0], args.bc_steps, g, hidden)

    critic_loss = train_critic(demos, args.critic_steps, g, hidden)
    critic = load_trained_qvalue(critic_loss)  # a standalone copy of the trained member 0
    with torch.no_grad():
        progress = critic_loss.support.mean(critic(demos[:, 0].clone())["state_action_value_logits"][..., -1, :])
    keep = progress > 0.5
    labels = demos["next", "reward"][:, -1, 0] > 0
    filter_accuracy = (keep == labels).float().mean().item()
    if not keep.any():  # filtered BC would sample from no demos
        parser.error(f"the progress filter kept none of the {args.demos} demos (--demos {args.demos}, "
                     f"--wrong {args.wrong}, --critic-steps {args.critic_steps}): filtered BC has nothing to train "
                     f"on; raise --demos or --critic-steps")
    bc_filtered = train_bc(demos[:, 0][keep], args.bc_steps, g, hidden)

    predictor = steer(bc_all, critic, critic_loss.support, args.steer_steps, g, hidden)

    results = {
        "demo_success": demo_success,
        "bc_all": evaluate(bc_all, g),
        "bc_filtered": evaluate(bc_filtered, g),
        "bc_all_steered": evaluate(bc_all, g, predictor),
        "filter_accuracy": filter_accuracy,
        "kept_fraction": keep.float().mean().item(),
        "wall_s": round(time.perf_counter() - start, 1),
    }
    print(f"demos: {args.demos} episodes, {demo_success:.1%} successful")
    print(f"progress filter: kept {results['kept_fraction']:.1%}, agrees with the true outcome on {filter_accuracy:.1%}")
    print(f"{'policy':28s} success")
    for name in ("bc_all", "bc_filtered", "bc_all_steered"):
        print(f"{name:28s} {results[name]:.1%}")
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()
