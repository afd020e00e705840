"""The categorical critic recovers the analytic Q of a sparse-reward chain (offline TD3+BC)."""
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.transforms import ActionChunkTransform
from torchrl.objectives import SoftUpdate

from torchrl_grrl.modules.mlp_chunk import MLPChunkActor, MLPChunkCritic
from torchrl_grrl.objectives import CategoricalTD3BCLoss, load_trained_qvalue

L, DECISION, H, GAMMA = 6, 2, 3, 0.9
STEPS = 1200
OBS = L + 1  # one-hot position + branch flag (0 before the decision, +-1 after)


def chain_dataset(episodes, generator):
    """Episodes of L steps; the sign of the action at step DECISION decides success."""
    success = torch.rand(episodes, generator=generator) < 0.5
    actions = torch.rand(episodes, L, 1, generator=generator) * 2 - 1
    sign = success.float() * 2 - 1
    actions[:, DECISION, 0] = sign * (0.2 + 0.8 * actions[:, DECISION, 0].abs())
    obs = torch.zeros(episodes, L + 1, OBS)
    obs[:, torch.arange(L), torch.arange(L)] = 1.0
    obs[:, DECISION + 1 :, L] = sign.unsqueeze(-1)
    reward = torch.zeros(episodes, L, 1)
    reward[:, -1, 0] = success.float()
    done = torch.zeros(episodes, L, 1, dtype=torch.bool)
    done[:, -1] = True
    td = TensorDict(
        {
            "observation": obs[:, :-1],
            "action": actions,
            "next": {"observation": obs[:, 1:], "reward": reward, "done": done, "terminated": done.clone()},
        },
        [episodes, L],
    )
    return ActionChunkTransform(H)(td), success


def test_categorical_critic_recovers_the_analytic_q():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    data, success = chain_dataset(256, g)
    actor = TensorDictModule(MLPChunkActor(OBS, 1, H, hidden=(64, 64)), ["observation"], [("vla_action", "chunk")])
    critic = TensorDictModule(
        MLPChunkCritic(OBS, 1, H, num_atoms=51, hidden=(64, 64)),
        ["observation", ("vla_action", "chunk")],
        ["state_action_value_logits"],
    )
    loss = CategoricalTD3BCLoss(actor, critic, gamma=GAMMA, policy_noise=0.1, noise_clip=0.2, bounds=(-1.0, 1.0))
    updater = SoftUpdate(loss, tau=0.05)
    optim = torch.optim.Adam(loss.parameters(), lr=2e-3)
    for step in range(STEPS):
        batch = data[torch.randint(0, 256, (64,), generator=g)]
        out = loss(batch)
        optim.zero_grad()
        (out["loss_qvalue"] + (out["loss_actor"] if step % 2 == 0 else 0.0)).backward()
        optim.step()
        updater.step()

    # analytic: head j at t returns gamma^(L-1-t) on success. The outcome is fixed by the
    # data when a[t..t+j] contains the decision step (or the state is past it), and by the
    # policy otherwise, which TD3+BC drives to the successful sign.
    t = torch.arange(L).view(L, 1)
    j = torch.arange(H).view(1, H)
    from_data = (t + j >= DECISION).float()  # [L, H]
    outcome = from_data * success.float().view(-1, 1, 1) + (1 - from_data)
    analytic = GAMMA ** (L - 1 - t) * outcome  # [E, L, H]
    trained = load_trained_qvalue(loss)  # the ensemble's params live in the loss
    with torch.no_grad():
        pred = loss.support.mean(trained(data.clone())["state_action_value_logits"])  # [E, L, H]
    valid = ~data["action_is_pad"]
    error = (pred - analytic).abs()[valid]
    assert error.mean() < 0.05, error.mean()
    assert (pred >= -1e-6).all() and (pred <= 1 + 1e-6).all()
    # the offline actor, pushed by Q, picks the successful sign at the decision step
    with torch.no_grad():
        chosen = actor.module(data["observation"][:, DECISION])[:, 0, 0]
    assert (chosen > 0).float().mean() > 0.9
