"""The one way to get a trained critic out of a TorchRL loss.

TorchRL losses (TorchRL's ``TD3BCLoss``, :class:`~torchrl_grrl.objectives.CategoricalTD3BCLoss`)
train a functional, stacked copy of their critic ensemble (``loss.qvalue_network_params``, one
slice per member); the modules handed to the loss keep their initial weights. Copy the trained
weights back with :func:`load_trained_qvalue` before scoring with the critic or saving it.
:func:`load_loss_state` restores a loss's own ``state_dict`` (a resumed training).
"""
from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModuleBase

__all__ = ["load_loss_state", "load_trained_qvalue"]


@torch.no_grad()
def load_trained_qvalue(loss, into: TensorDictModuleBase | Sequence[TensorDictModuleBase] | None = None, *,
                        member: int = 0, target: bool = False):
    """Copy the trained critic weights of ``loss`` into ``into`` (in place).

    Args:
        loss (LossModule): a trained loss with ``qvalue_network_params`` (stacked over the ensemble).
        into (TensorDictModuleBase, a sequence of them, or None): one module receives member
            ``member``; a sequence of modules (e.g. ``model.qvalue_networks()``, which share the
            model's weights) receives every member, ``into[i]`` member ``i``; ``None``: a
            standalone deep copy of the loss's critic module receives member ``member``.

    Keyword Args:
        member (int): the ensemble member for a single module. Defaults to ``0``.
        target (bool): copy the target parameters instead (a ``ValueError`` if the loss keeps
            none, e.g. ``delay_qvalue=False``). Defaults to ``False``.

    Returns:
        ``into`` (or the new copy), updated in place.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.objectives import TD3BCLoss
        >>> class Q(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.net = torch.nn.Linear(5, 1)
        ...     def forward(self, observation, action):
        ...         return self.net(torch.cat([observation, action], -1))
        >>> actor = TensorDictModule(torch.nn.Linear(3, 2), ["observation"], ["action"])
        >>> critic = TensorDictModule(Q(), ["observation", "action"], ["state_action_value"])
        >>> loss = TD3BCLoss(actor, critic, bounds=(-1.0, 1.0))
        >>> trained = load_trained_qvalue(loss)  # a standalone copy of member 0
        >>> torch.equal(trained.module.net.weight, loss.qvalue_network_params[0]["module", "net", "weight"])
        True
    """
    # without target params (delay_qvalue=False) TorchRL's getattr returns the detached online ones
    if target and loss._modules.get("target_qvalue_network_params") is None:
        raise ValueError(
            "load_trained_qvalue: target=True, but the loss keeps no target critic parameters "
            "('target_qvalue_network_params'; built with delay_qvalue=False?)."
        )
    params = loss.target_qvalue_network_params if target else loss.qvalue_network_params
    members = params.batch_size[0]
    if isinstance(into, (Sequence, torch.nn.ModuleList)):  # a ModuleList is no abc.Sequence
        if len(into) != members:
            raise ValueError(f"load_trained_qvalue: {len(into)} modules for a critic ensemble of {members} members.")
        for i, module in enumerate(into):
            params[i].detach().to_module(module, inplace=True)
        return into
    if not 0 <= member < members:
        raise IndexError(f"load_trained_qvalue: member {member} out of {members}.")
    module = copy.deepcopy(loss.qvalue_network) if into is None else into
    params[member].detach().to_module(module, inplace=True)
    return module


@torch.no_grad()
def load_loss_state(obj, state_dict: dict) -> None:
    """``obj.load_state_dict(state_dict)``, including the expanded (stride-0) views TorchRL losses keep
    of shared buffers (e.g. a normaliser shared by every member of a critic ensemble): such an entry is
    written once, into the buffer it views (the shared module's own), so it loads whether or not that
    module was restored first. Objects that are not modules (optimisers, schedulers) load as usual.

    Raises:
        KeyError: ``state_dict`` lacks an entry of ``obj`` (saved by a different model config?).
        ValueError: an entry of ``state_dict`` has another shape than ``obj``'s (e.g. another
            ensemble size), or differs along a dimension that ``obj`` shares (its members would
            need different values of one buffer); nothing is loaded.
    """
    if not isinstance(obj, torch.nn.Module):
        obj.load_state_dict(state_dict)
        return
    own = obj.state_dict(keep_vars=True)
    missing = sorted(set(own) - set(state_dict))
    if missing:
        raise KeyError(f"checkpoint lacks {missing[:5]} (saved by a different model config?)")
    # copy_ would broadcast (a 1-member ensemble into every member): check all shapes before copying
    for k, t in own.items():
        if tuple(state_dict[k].shape) != tuple(t.shape):
            raise ValueError(
                f"checkpoint entry {k!r} has shape {list(state_dict[k].shape)}, expected {list(t.shape)} "
                "(saved by a different model config?)"
            )
    shared = {}
    for k, t in own.items():
        dims = [d for d, (st, size) in enumerate(zip(t.stride(), t.shape)) if st == 0 and size > 1]
        if dims:  # one buffer seen along `dims`: the saved entry must be one value along them too
            saved = state_dict[k]
            one = saved
            for d in dims:
                one = one.narrow(d, 0, 1)
            if not torch.equal(saved, one.expand_as(saved)):
                raise ValueError(
                    f"checkpoint entry {k!r} differs along dimension(s) {dims}, which share one buffer here "
                    "(saved by a model whose ensemble members had their own?)"
                )
            shared[k] = (dims, one)
    for k, t in own.items():
        if k in shared:
            dims, one = shared[k]
            view = t.data
            for d in dims:
                view = view.narrow(d, 0, 1)
            view.copy_(one)  # into the buffer the expanded entry views
        else:
            t.data.copy_(state_dict[k])
