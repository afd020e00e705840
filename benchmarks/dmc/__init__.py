"""Component benchmarks of the library on dm-control suite tasks (issue #18): ``python -m benchmarks.dmc``.

Modules: :mod:`.tasks` (suite tasks, scripted experts, mirror maps), :mod:`.demos` (the human-like
demonstrator, TED datasets), :mod:`.rows` (the benchmark rows), :mod:`.__main__` (the CLI, resume,
summary). Imports only ``torchrl_grrl``, TorchRL, tensordict, dm-control and the numeric stack.
"""
