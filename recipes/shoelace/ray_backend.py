"""``collector.backend=ray``: the rollout stages' simulators on a Ray cluster (docs/ray.md).

What runs where:

* ``collect_demos`` and ``evaluate``: every episode is one Ray task, the same function and arguments
  the local process pool runs (:func:`recipes.shoelace.collect_demos._demo_episode`,
  :func:`recipes.shoelace.rollouts._one_episode`), so the episodes are the local ones; Ray schedules
  the tasks on the cluster's CPUs (``collector.ray_num_cpus_per_worker`` each) and the driver
  gathers them (:func:`map_tasks`).
* ``warmup`` and ``steer``: TorchRL's ``Collector(backend="ray")`` (``RayCollector``), one remote
  collector actor per worker, each over one simulator; the policy's weights reach them through
  TorchRL's weight-sync scheme (``RayWeightSyncScheme``) before every batch, i.e. after every update
  round (:func:`recipes.shoelace.steering_setup.make_collector`).

The driver writes every dataset and checkpoint (atomically, as with the local backend): the run
directory stays the single source of truth, workers need no shared file system.

:func:`connect` joins (or starts) the cluster once per process and fails fast: an address that does
not answer within ``collector.ray_connect_timeout_s`` and a cluster with fewer CPUs than a stage asks
for are errors naming them, before any work starts. A Ray runtime already initialised in the
driver (``ray.init(...)`` by the caller, as the tests do) is used as it is.
"""
from __future__ import annotations

import contextlib
import math
import socket
import sys
import time
from functools import partial
from typing import Any, Callable, Iterable, Iterator

from recipes.shoelace.config import ray_host_port


class RayBackendError(RuntimeError):
    """The Ray cluster cannot run a stage: unreachable, not installed, or short of resources."""


def use_ray(cfg) -> bool:
    """Whether ``cfg`` runs its rollouts on Ray (``collector.backend=ray``)."""
    collector = cfg.get("collector")
    return collector is not None and str(collector.backend) == "ray"


def _import_ray():
    try:
        import ray
    except ImportError as err:
        raise RayBackendError("collector.backend=ray needs the 'ray' package, which is not installed "
                              "(pip install 'torchrl-grrl[ray]').") from err
    return ray


def _resolve_auto(address: str) -> str:
    """The ``host:port`` that ``ray.init(address="auto")`` would join: ``RAY_ADDRESS``, else the cluster
    the last ``ray start`` on this machine recorded (Ray's own lookup), so that it is probed first -- a
    recorded head that has since died would otherwise be retried for minutes."""
    from ray._private import services

    try:
        found = services.canonicalize_bootstrap_address("auto")
    except ConnectionError:
        found = None
    if found is None:
        raise RayBackendError(
            "collector.ray_address=auto: no Ray cluster to join (RAY_ADDRESS is not set and no `ray start` "
            "ran on this machine). Start one (`ray start --head`), name its address "
            "(collector.ray_address=<head>:6379) or start one in this process (collector.ray_address=local).")
    return found


def _probe(address: str, timeout: float, *, named: str) -> None:
    """A TCP connection to ``address``'s host and port within ``timeout`` seconds, or an error naming it
    (``named``: the address as configured; ``auto`` resolves to another).

    ``ray.init`` retries an address that does not answer for a long time (and then may report an
    unrelated authentication error): a quick probe of the port first says what is wrong."""
    host, port = ray_host_port(address)
    t0 = time.monotonic()
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return
    except OSError as err:
        via = f" (found by auto: RAY_ADDRESS or the last `ray start` here; `ray stop` forgets a dead one)" \
            if named != address else ""
        raise RayBackendError(
            f"collector.ray_address={named}: nothing answers at {host}:{port}{via} "
            f"({type(err).__name__}: {err}; waited {time.monotonic() - t0:.1f} s of "
            f"collector.ray_connect_timeout_s={timeout:g}). Start the head node there "
            f"(`ray start --head --port={port}`) or point collector.ray_address at a running one.") from None


@contextlib.contextmanager
def _gcs_wait(timeout: float):
    """Ray's own retry budget for reaching a cluster's GCS, bounded by ``timeout`` seconds for one
    ``ray.init``: about ``RAY_gcs_server_port_wait_time_s`` attempts of ``RAY_gcs_rpc_server_connect_timeout_s``
    plus a one-second pause each (Ray's defaults retry for about 20 s; values the user set are kept)."""
    import os

    want = {"RAY_gcs_server_port_wait_time_s": str(max(1, math.ceil(timeout / 2))),
            "RAY_gcs_rpc_server_connect_timeout_s": "1"}
    set_here = [k for k in want if k not in os.environ]
    os.environ.update({k: want[k] for k in set_here})
    try:
        yield
    finally:
        for k in set_here:
            os.environ.pop(k, None)


def connect(cfg, *, cpus: float, what: str):
    """The ``ray`` module, connected to the cluster ``collector.ray_address`` names, with at least
    ``cpus`` CPUs in total (``what``: the stage and workers that ask for them, for the error message).

    ``auto``: the cluster ``RAY_ADDRESS`` or the last ``ray start`` on this machine names (an error
    when there is none); ``local``: a new single-machine cluster started here; ``<host>:<port>``: that
    head node, probed first."""
    ray = _import_ray()
    address = str(cfg.collector.ray_address)
    timeout = float(cfg.collector.ray_connect_timeout_s)
    if not ray.is_initialized():
        target = _resolve_auto(address) if address == "auto" else address
        if target != "local":
            _probe(target, timeout, named=address)
        kwargs: dict[str, Any] = {"address": target}
        if address == "local":
            kwargs["include_dashboard"] = False  # a throw-away cluster: no web server on the driver's cores
        t0 = time.monotonic()
        try:
            with _gcs_wait(timeout):
                ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise RayBackendError(
                f"collector.ray_address={address}: could not join a Ray cluster in "
                f"{time.monotonic() - t0:.1f} s ({type(err).__name__}: {str(err).splitlines()[0]}). Is a Ray head "
                f"node (`ray start --head`) running there, of this Ray version, and is its token in "
                f"~/.ray/auth_token (`ray get-auth-token` on the head)?") from err
    have = float(ray.cluster_resources().get("CPU", 0.0))
    if have < cpus:
        nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        raise RayBackendError(
            f"collector.backend=ray: {what} asks for {cpus:g} CPUs, the Ray cluster at "
            f"{ray.get_runtime_context().gcs_address} has {have:g} CPUs on {nodes} node(s) (`ray status`). "
            f"Add nodes (`ray start --address=<head>:6379` on each), lower the stage's workers or "
            f"collector.ray_num_cpus_per_worker.")
    return ray


def stage_cpus(cfg, stage: str) -> tuple[float, str] | None:
    """``(CPUs, what asks for them)`` a rollout stage needs of the cluster at once; ``None`` for the others.

    An episode task (collect_demos, evaluate) must fit; warmup's and steer's collector actors hold their
    CPUs while they collect, steer's periodic evaluation (``steer.eval_every``) runs one task beside them."""
    c = worker_cpus(cfg)
    if stage in ("collect_demos", "evaluate"):
        return c, f"{stage} (one episode task of collector.ray_num_cpus_per_worker={c:g} CPUs)"
    if stage == "warmup":
        return _collector_ask(cfg, "warmup", int(cfg.warmup.workers), 0)
    if stage == "steer":
        return _collector_ask(cfg, "steer", int(cfg.steer.workers), 1 if int(cfg.steer.eval_every) else 0)
    return None


def _collector_ask(cfg, what: str, workers: int, tasks_alongside: int) -> tuple[float, str]:
    c = worker_cpus(cfg)
    alongside = f" + {tasks_alongside} evaluation task(s) while it collects" if tasks_alongside else ""
    return ((workers + tasks_alongside) * c,
            f"{what} ({workers} collector workers{alongside}, x collector.ray_num_cpus_per_worker={c:g})")


def preflight(cfg, stages) -> None:
    """Join the cluster and check it has the CPUs every one of ``stages`` asks for, before the first runs
    (a short cluster fails now, not after the offline stages' hours)."""
    if not use_ray(cfg):
        return
    asks = [a for a in (stage_cpus(cfg, s) for s in stages) if a is not None]
    if asks:
        cpus, what = max(asks, key=lambda a: a[0])
        connect(cfg, cpus=cpus, what=what)


def worker_cpus(cfg) -> float:
    """CPUs Ray reserves for each remote worker (an episode task or a collector actor)."""
    return float(cfg.collector.ray_num_cpus_per_worker)


def map_tasks(cfg, fn: Callable, calls: Iterable[tuple], *, what: str) -> Iterator[tuple[int, Any]]:
    """``(index, fn(*args))`` for every ``args`` of ``calls``, each one Ray task, in order of completion.

    The arguments every call shares (the same object, e.g. the pickled executor or the env kwargs) are
    put in Ray's object store once. Ray runs as many tasks at once as the cluster's CPUs hold
    (``collector.ray_num_cpus_per_worker`` each); the rest wait in Ray's queue. An error in one task
    cancels the others and is raised here."""
    calls = list(calls)
    ray = connect(cfg, cpus=worker_cpus(cfg), what=f"{what} (one episode task of "
                  f"collector.ray_num_cpus_per_worker={worker_cpus(cfg):g} CPUs)")
    # Ray's default retries: a task whose worker or node died runs again elsewhere (an episode is a function
    # of its arguments, so the rerun is the same episode); an exception in the episode is not retried
    remote = ray.remote(num_cpus=worker_cpus(cfg))(fn)
    shared: dict[int, Any] = {}
    counts: dict[int, int] = {}
    for args in calls:
        for a in args:
            if not isinstance(a, (int, float, str, type(None))):
                counts[id(a)] = counts.get(id(a), 0) + 1
    refs = {}
    for i, args in enumerate(calls):
        resolved = []
        for a in args:
            if counts.get(id(a), 0) > 1:
                if id(a) not in shared:
                    shared[id(a)] = ray.put(a)
                a = shared[id(a)]
            resolved.append(a)
        refs[remote.remote(*resolved)] = i
    pending = list(refs)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield refs[ready[0]], ray.get(ready[0])
    finally:
        for ref in pending:  # an error or an abandoned generator: stop what has not run
            ray.cancel(ref, force=False)


def _remote_collector_class():
    """TorchRL's ``Collector`` with a one-line ``repr``: Ray names an actor's log lines by its repr, and
    the collector's (env, policy and its modules) is a hundred lines, printed to the driver per actor."""
    from torchrl.collectors import Collector

    class RemoteCollector(Collector):
        def __repr__(self) -> str:
            return f"Collector(worker={getattr(self, 'worker_idx', '?')})"

    return RemoteCollector  # pickled by value (cloudpickle) into the actors


def make_ray_collector(cfg, policy, *, workers: int, seed: int, steps_per_env: int, what: str,
                       tasks_alongside: int = 0):
    """TorchRL's ``Collector(backend="ray")`` of ``policy``: ``workers`` remote collector actors, each over
    one simulator, batches ``[workers, steps_per_env]`` as the local batched env's.

    Worker ``i``'s simulator is seeded with the seed ``env.set_seed(seed)`` gives worker ``i`` of the local
    batched env (:func:`recipes.shoelace.rollouts.worker_seeds`). The collector is synchronous (every
    worker contributes to every batch, as in the local lock-step) and pushes the driver's policy weights
    (parameters and buffers, the exploration scale included) to every worker before each batch
    (``update_after_each_batch``, TorchRL's ``RayWeightSyncScheme``): whatever the driver updated while it
    held the last batch -- an update round of ``steer`` -- is what the workers roll out next.

    The actors hold their CPUs while the collector lives: ``tasks_alongside`` episode tasks that must run
    meanwhile (``steer``'s periodic evaluation) are counted in the CPUs the cluster must have, else
    they would wait for CPUs the collector never frees."""
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType
    from torchrl.weight_update import RayWeightSyncScheme

    from recipes.shoelace.rollouts import env_kwargs, make_seeded_env, worker_seeds

    c = worker_cpus(cfg)
    cpus, asks = _collector_ask(cfg, what, workers, tasks_alongside)
    connect(cfg, cpus=cpus, what=asks)
    env_kw = env_kwargs(cfg)
    RemoteCollector = _remote_collector_class()
    makers = [partial(make_seeded_env, env_kw, s) for s in worker_seeds(seed, workers)]
    # total_frames: RayCollector (TorchRL 0.15) compares it literally, so -1 ("endless") would yield nothing
    collector = Collector(makers, policy, backend="ray", sync=True, frames_per_batch=workers * steps_per_env,
                          total_frames=sys.maxsize, exploration_type=ExplorationType.RANDOM,
                          backend_options={"remote_configs": {"num_cpus": c}, "update_after_each_batch": True,
                                           "collector_class": RemoteCollector,
                                           "weight_sync_schemes": {"policy": RayWeightSyncScheme()}})
    collector.update_policy_weights_(policy)  # connects the scheme's senders and receivers before collection
    return collector
