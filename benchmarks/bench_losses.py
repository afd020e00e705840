"""Time one update of CategoricalTD3BCLoss against TorchRL's TD3BCLoss.

Same hidden layers (256-256 ReLU MLPs, tanh-squashed actor), batch 256, 17-d observations, 6-d actions;
an update is the loss forward, one backward through actor + critic terms, an
Adam step and a SoftUpdate. Both chunk critics are timed: :class:`MLPChunkCritic` (one MLP pass per
head) and :class:`MaskedChunkCritic` (every head in one masked pass; at H=1 a plain MLP). The two are measured interleaved in the same
process, so the ratio is robust to machine load; the H=8 row uses [32, 8]
slices (256 chunk starts, 8 heads each).

    python benchmarks/bench_losses.py [--rounds 15] [--iters 20] [--threads 1] [--profile]

``--profile`` adds a per-part breakdown of each categorical case (the loss terms' forwards, the
bootstrap target alone, the backward, Adam, SoftUpdate). Ends with one JSON line:
categorical_td3bc_over_torchrl_td3bc, h8_over_h1 (the H=8 update over the H=1 update at equal chunk
starts, per-head critic), h8_over_h1_masked (the same with the masked critic), update_ms_h8, update_ms_h1,
update_ms_h8_masked, torchrl_td3bc_update_ms, and cpu (the machine: ratios compare only on the same CPU).
h8_over_h1_spread and h8_over_h1_masked_spread give the quartiles of the same ratio taken round by round (both
cases of a round run seconds apart), the spread to read a ratio near a goal against.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("RL_WARNINGS", "False")

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.transforms import ActionChunkTransform
from torchrl.modules import MLP, Actor, ValueOperator
from torchrl.objectives import SoftUpdate, TD3BCLoss

from torchrl_grrl.modules.mlp_chunk import MaskedChunkCritic, MLPChunkActor, MLPChunkCritic
from torchrl_grrl.objectives import CategoricalTD3BCLoss

from machine_info import cpu_description

OBS, ACT, BATCH, HIDDEN = 17, 6, 256, (256, 256)


def torchrl_td3bc():
    spec = Bounded(-torch.ones(ACT), torch.ones(ACT), (ACT,))
    actor = Actor(nn.Sequential(MLP(in_features=OBS, out_features=ACT, num_cells=list(HIDDEN), activation_class=nn.ReLU), nn.Tanh()), spec=spec)

    class Q(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = MLP(in_features=OBS + ACT, out_features=1, num_cells=list(HIDDEN), activation_class=nn.ReLU)

        def forward(self, obs, act):
            return self.net(torch.cat([obs, act], -1))

    qvalue = ValueOperator(Q(), in_keys=["observation", "action"])
    loss = TD3BCLoss(actor, qvalue, action_spec=spec)
    loss.make_value_estimator(gamma=0.99)
    data = TensorDict(
        {
            "observation": torch.randn(BATCH, OBS),
            "action": torch.rand(BATCH, ACT) * 2 - 1,
            "next": {
                "observation": torch.randn(BATCH, OBS),
                "reward": torch.rand(BATCH, 1),
                "done": torch.zeros(BATCH, 1, dtype=torch.bool),
                "terminated": torch.zeros(BATCH, 1, dtype=torch.bool),
            },
        },
        [BATCH],
    )
    return loss, data


def categorical(horizon: int, slices: int, steps: int, check_inputs: bool = True, critic_cls=MLPChunkCritic):
    actor = TensorDictModule(MLPChunkActor(OBS, ACT, horizon, hidden=HIDDEN), ["observation"], [("vla_action", "chunk")])
    critic = TensorDictModule(
        critic_cls(OBS, ACT, horizon, num_atoms=51, hidden=HIDDEN),
        ["observation", ("vla_action", "chunk")],
        ["state_action_value_logits"],
    )
    loss = CategoricalTD3BCLoss(actor, critic, bounds=(-1.0, 1.0), check_inputs=check_inputs)
    data = TensorDict(
        {
            "observation": torch.randn(slices, steps, OBS),
            "action": torch.rand(slices, steps, ACT) * 2 - 1,
            "next": {
                "observation": torch.randn(slices, steps, OBS),
                "reward": torch.rand(slices, steps, 1),
                "done": torch.zeros(slices, steps, 1, dtype=torch.bool),
                "terminated": torch.zeros(slices, steps, 1, dtype=torch.bool),
            },
        },
        [slices, steps],
    )
    data = ActionChunkTransform(horizon)(data)
    if steps == 1:
        data = data.squeeze(-1)  # a flat batch of single-step chunks
    return loss, data


class Updater:
    def __init__(self, loss, data):
        self.loss, self.data = loss, data
        self.optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
        self.target = SoftUpdate(loss, tau=0.005)

    def __call__(self):
        out = self.loss(self.data)
        self.optim.zero_grad(set_to_none=True)
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        self.optim.step()
        self.target.step()


def per_update_ms(update, iters):
    start = time.perf_counter()
    for _ in range(iters):
        update()
    return (time.perf_counter() - start) / iters * 1e3


def paired_quartiles(numerator: list[float], denominator: list[float]) -> list[float]:
    """Lower and upper quartile of the per-round ratios ``numerator[i] / denominator[i]``."""
    ratios = [a / b for a, b in zip(numerator, denominator, strict=True)]
    if len(ratios) == 1:  # one round: its ratio is both quartiles
        return [round(ratios[0], 3)] * 2
    q = statistics.quantiles(ratios, n=4, method="inclusive")
    return [round(q[0], 3), round(q[2], 3)]


def profile_parts(update: Updater, iters: int, repeats: int = 5) -> dict[str, float]:
    """Milliseconds per call of each part of one update (the forwards overlap: the critic term
    includes its bootstrap target): the median of ``repeats`` interleaved timings of ``iters`` calls each,
    so that one slow moment of a shared machine does not land on one part."""
    loss, data = update.loss, update.data

    def backward():
        out = loss(data)
        (out["loss_actor"] + out["loss_qvalue"]).backward()

    calls = {
        "bootstrap target (no grad)": lambda: loss.target_distribution(data),
        "critic term forward (with its target)": lambda: loss.qvalue_loss(data),
        "actor term forward": lambda: loss.actor_loss(data),
        "forward": lambda: loss(data),
        "forward + backward": backward,
        "Adam step": update.optim.step,
        "SoftUpdate": update.target.step,
    }
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            times[name].append(per_update_ms(call, iters))
    median = {name: statistics.median(v) for name, v in times.items()}
    parts = {name: median[name] for name in list(calls)[:3]}
    parts["backward (both terms)"] = median["forward + backward"] - median["forward"]
    parts["Adam step"] = median["Adam step"]
    parts["SoftUpdate"] = median["SoftUpdate"]
    return parts


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--profile", action="store_true", help="print a per-part breakdown of each categorical case")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cases = {
        "torchrl TD3BCLoss (H=1)": Updater(*torchrl_td3bc()),
        "CategoricalTD3BCLoss H=1": Updater(*categorical(1, BATCH, 1)),
        "CategoricalTD3BCLoss H=1, check_inputs=False": Updater(*categorical(1, BATCH, 1, check_inputs=False)),
        "CategoricalTD3BCLoss H=8, [32, 8] slices": Updater(*categorical(8, 32, 8)),
        "CategoricalTD3BCLoss H=1, masked critic": Updater(*categorical(1, BATCH, 1, critic_cls=MaskedChunkCritic)),
        "CategoricalTD3BCLoss H=8, [32, 8] slices, masked critic": Updater(
            *categorical(8, 32, 8, critic_cls=MaskedChunkCritic)),
    }
    times = {name: [] for name in cases}
    for update in cases.values():
        per_update_ms(update, 5)  # warm-up
    for _ in range(args.rounds):
        for name, update in cases.items():
            times[name].append(per_update_ms(update, args.iters))
    median = {name: statistics.median(v) for name, v in times.items()}
    base = median["torchrl TD3BCLoss (H=1)"]
    cpu = cpu_description()
    print(f"{cpu}\none update, batch {BATCH}, obs {OBS}, action {ACT}, MLP {HIDDEN}, {args.threads} thread(s); "
          f"median of {args.rounds} interleaved rounds x {args.iters} updates")
    print(f"{'case':48s} {'ms/update':>10s} {'vs TD3BCLoss':>13s}")
    for name, value in median.items():
        print(f"{name:48s} {value:10.2f} {value / base:12.2f}x")
    if args.profile:
        for name, update in cases.items():
            if not name.startswith("CategoricalTD3BCLoss"):
                continue
            parts = profile_parts(update, args.iters)
            print(f"\n{name}: per part (ms; share of the measured update, {median[name]:.2f} ms)")
            for part, ms in parts.items():
                print(f"  {part:46s} {ms:8.2f} {ms / median[name]:7.0%}")
    ratio = median["CategoricalTD3BCLoss H=1"] / base
    h8 = median["CategoricalTD3BCLoss H=8, [32, 8] slices"]
    spread = paired_quartiles(times["CategoricalTD3BCLoss H=8, [32, 8] slices"], times["CategoricalTD3BCLoss H=1"])
    spread_masked = paired_quartiles(times["CategoricalTD3BCLoss H=8, [32, 8] slices, masked critic"],
                                     times["CategoricalTD3BCLoss H=1, masked critic"])
    print(f"\nH=8 over H=1, round by round (quartiles): per-head critic {spread[0]:.3f}-{spread[1]:.3f}, "
          f"masked critic {spread_masked[0]:.3f}-{spread_masked[1]:.3f}")
    headline = {
        "categorical_td3bc_over_torchrl_td3bc": round(ratio, 3),
        "h8_over_h1": round(h8 / median["CategoricalTD3BCLoss H=1"], 3),
        "h8_over_h1_masked": round(median["CategoricalTD3BCLoss H=8, [32, 8] slices, masked critic"]
                                   / median["CategoricalTD3BCLoss H=1, masked critic"], 3),
        "h8_over_h1_spread": spread,
        "h8_over_h1_masked_spread": spread_masked,
        "update_ms_h8": round(median["CategoricalTD3BCLoss H=8, [32, 8] slices"], 3),
        "update_ms_h1": round(median["CategoricalTD3BCLoss H=1"], 3),
        "update_ms_h8_masked": round(median["CategoricalTD3BCLoss H=8, [32, 8] slices, masked critic"], 3),
        "torchrl_td3bc_update_ms": round(base, 3),
        "cpu": cpu,
    }
    print(json.dumps(headline))
    return headline


if __name__ == "__main__":
    main()
