"""Will a config's actors and learners fit on a cluster? Resource bundles packed onto node types.

Why: Ray never rejects a request that no node can satisfy; the actor or placement group just stays
pending (at best with an autoscaler warning), so a config that cannot be scheduled shows up as a job
that hangs after the GPUs are rented. This module computes every bundle a stage requests, with the
functions the code requests it with (``sim_pool.actor_resources``, ``learner_group.learner_resources``;
prep's shard tasks ask for 1 CPU and 1 of ``PrepConfig.shard_resource``), and packs each
stage's bundles onto the node types of a cluster file: a Ray cluster launcher YAML
(``available_node_types`` x ``max_workers``) or a KubeRay ``RayCluster`` (worker groups x
``maxReplicas``), read by ``clear.cluster.cluster_files``. What does not fit is reported by name, with
the resource that runs out. On CARLA (``env.backend: carla``) each env holds one CARLA server of its
node, so a node that can take more envs than ``env.carla.servers_per_host`` is reported too.

Stages run one after another (each releases its actors before the next starts), so each stage is
checked on its own; within a stage every bundle must fit at once (finetune's simulators and learners
run together, and Ray Train reserves all learners in one placement group).

    python pipelines/fit_check.py --cluster infra/ray-cluster.yaml --config infra/full_paper.yaml

Not modelled: memory and object-store memory, GPU memory, and anything Ray itself starts (the Ray
Train controller and the job's driver ask for 0 CPUs).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from clear.cluster.cluster_files import ACCELERATOR_PREFIX, Cluster, NodeType

# Ray accounts resources in fixed point, 1/10000 of a unit; so does this check, so that e.g. 32 x 0.001
# of a tag adds up exactly as Ray adds it (floats would drift past a node's capacity by 1e-16).
RESOURCE_UNIT = 10_000


@dataclass(frozen=True)
class Demand:
    """``count`` identical bundles one stage needs at the same time, e.g. its 32 simulator actors."""

    name: str  # the config section that asks for them, e.g. "finetune.simulators"
    bundle: Mapping[str, float]  # what each one requests: {"CPU": 2, "GPU": 1, "accelerator_type:V100": 0.001}
    count: int
    # On CARLA (env.backend: carla): the envs each bundle drives, each holding one server of its node, and
    # the servers the supervisor runs per node (env.carla.servers_per_host). 0: not on CARLA.
    carla_envs_per_bundle: int = 0
    carla_servers_per_node: int = 0
    queued: bool = False  # tasks, not actors: ``count`` is what must fit, but as many run as the nodes hold


@dataclass
class FitReport:
    """Where one stage's bundles went, and what found no room (with why)."""

    stage: str
    placed: dict[str, Counter[str]] = field(default_factory=dict)  # demand -> node type -> bundles
    unplaced: dict[str, int] = field(default_factory=dict)  # demand -> bundles that found no node
    reasons: dict[str, str] = field(default_factory=dict)  # demand -> why (for each unplaced demand)
    short_of_servers: dict[str, str] = field(default_factory=dict)  # demand -> a node with too few CARLA servers

    @property
    def ok(self) -> bool:
        return not self.unplaced and not self.short_of_servers

    def describe(self) -> str:
        lines = []
        for name, where in self.placed.items():
            spread = ", ".join(f"{node}: {n}" for node, n in sorted(where.items())) or "nowhere"
            missing = self.unplaced.get(name, 0)
            verdict = f"{missing} DO NOT FIT: {self.reasons[name]}" if missing else "fits"
            if name in self.short_of_servers:
                verdict += f"; TOO FEW CARLA SERVERS: {self.short_of_servers[name]}"
            lines.append(f"{self.stage}: {name} x{sum(where.values()) + missing} -> {spread}; {verdict}")
        return "\n".join(lines)


# --- what the code requests -------------------------------------------------------------------------


def _bundle(**amounts: float) -> dict[str, float]:
    return {name: float(value) for name, value in amounts.items() if value}  # Ray ignores 0 requests


def _carla_servers(env: Any) -> int:
    """The CARLA servers per node a ``DriveEnvConfig`` expects (0: not on CARLA)."""
    return env.carla.servers_per_host if env is not None and env.backend == "carla" else 0


def simulator_demand(name: str, pool: Any, simulator_resource: str, env: Any = None) -> Demand | None:
    """The actors of a ``SimPoolConfig`` as ``SimulatorPool.__init__`` requests them (None: in-process pool);
    ``env``, the stage's ``DriveEnvConfig``, tells whether each of an actor's envs needs a CARLA server."""
    from clear.rollout.sim_pool import actor_resources

    if pool.backend != "ray":
        return None  # backend=local steps the envs in the caller's process: nothing to place
    asked = actor_resources(pool, simulator_resource)
    bundle = _bundle(**{"CPU": asked["num_cpus"], "GPU": asked["num_gpus"], **asked["resources"]})
    servers = _carla_servers(env)
    return Demand(name, bundle, pool.num_actors, pool.envs_per_actor if servers else 0, servers)


def learner_demand(name: str, num_workers: int, use_gpu: bool, cpus_per_worker: float, learner_resource: str) -> Demand:
    """Ray Train workers as ``fit_learner_group`` requests them: {CPU, learner tag: 1} (+ 1 GPU with use_gpu)."""
    from clear.cluster.learner_group import learner_resources

    return Demand(
        name,
        _bundle(**{**learner_resources(cpus_per_worker, learner_resource), "GPU": 1 if use_gpu else 0}),
        num_workers,
    )


def finetune_demands(config: Any, prefix: str = "finetune") -> list[Demand]:
    """A ``FinetuneConfig``'s simulators and learners, which run at the same time."""
    demands = [
        learner_demand(
            f"{prefix}.learners",
            config.num_learners,
            config.use_gpu,
            config.cpus_per_learner,
            config.cluster.learner_resource,
        )
    ]
    simulators = simulator_demand(
        f"{prefix}.simulators", config.simulators, config.cluster.simulator_resource, config.env
    )
    return demands + ([simulators] if simulators else [])


def pretrain_demands(config: Any, prefix: str = "pretrain") -> list[Demand]:
    """A ``PretrainConfig``'s learner group."""
    return [
        learner_demand(
            f"{prefix}.learners",
            config.num_workers,
            config.use_gpu,
            config.cpus_per_worker,
            config.cluster.learner_resource,
        )
    ]


def prep_demands(config: Any, prefix: str = "prep") -> list[Demand]:
    """Prep's expert-driving tasks: ``drive_shard`` asks for 1 CPU (a task's default) and 1 of its tag
    (``PrepConfig.shard_resource``). Tasks queue, so one that fits is enough for the stage to finish."""
    servers = _carla_servers(config.env)  # a task drives one env: one server of its node while it runs
    bundle = {"CPU": 1.0, config.shard_resource: 1.0}
    return [Demand(f"{prefix}.drive_shard", bundle, 1, 1 if servers else 0, servers, queued=True)]


def evaluate_demands(config: Any, prefix: str = "evaluate") -> list[Demand]:
    """Evaluate's simulator pool (its policies run in the driver)."""
    simulators = simulator_demand(
        f"{prefix}.simulators", config.simulators, config.cluster.simulator_resource, config.env
    )
    return [simulators] if simulators else []


def pipeline_demands(config: Any) -> dict[str, list[Demand]]:
    """Every stage of a ``FullConfig`` (pipelines/full.py), by stage name, in the order they run."""
    return {
        "prep": prep_demands(config.prep),
        "pretrain": pretrain_demands(config.pretrain),
        "finetune": finetune_demands(config.finetune),
        "evaluate": evaluate_demands(config.evaluate),
    }


# --- packing ----------------------------------------------------------------------------------------


def _units(resources: Mapping[str, float]) -> Counter[str]:
    return Counter({name: round(value * RESOURCE_UNIT) for name, value in resources.items()})


def _fits(need: Counter[str], free: Counter[str]) -> bool:
    return all(free[name] >= amount for name, amount in need.items())


def check_fit(stage: str, demands: Sequence[Demand], cluster: Cluster) -> FitReport:
    """Pack one stage's bundles onto the cluster, first fit, largest bundles first.

    First-fit decreasing is a heuristic, not an exact solver: a packing it reports is always a real one,
    but a mix of differently shaped bundles competing for the same nodes could be rejected although
    some packing exists. For groups of identical bundles that want different node types (simulators on
    V100 nodes, learners on the H100 node) it is exact.
    """
    report = FitReport(stage, {d.name: Counter() for d in demands})
    # Nodes in use and what is still free on each: the head always exists, workers are added as needed.
    nodes: list[NodeType] = [cluster.head]
    free: list[Counter[str]] = [_units(cluster.head.resources)]
    started: Counter[str] = Counter()
    order = sorted(demands, key=lambda d: tuple(d.bundle.get(k, 0.0) for k in ("GPU", "CPU")), reverse=True)
    for demand in order:
        need = _units(demand.bundle)
        for _ in range(demand.count):
            at = next((i for i, left in enumerate(free) if _fits(need, left)), None)
            if at is None and (cluster.max_workers is None or len(nodes) - 1 < cluster.max_workers):
                for node_type in cluster.workers:
                    if started[node_type.name] < node_type.max_count and _fits(need, _units(node_type.resources)):
                        started[node_type.name] += 1
                        nodes.append(node_type)
                        free.append(_units(node_type.resources))
                        at = len(nodes) - 1
                        break
            if at is None:
                report.unplaced[demand.name] = report.unplaced.get(demand.name, 0) + 1
                continue
            free[at].subtract(need)
            report.placed[demand.name][nodes[at].name] += 1
    for demand in demands:
        if demand.name in report.unplaced:
            report.reasons[demand.name] = _why(demand, cluster)
        shortage = _carla_shortage(demand, cluster)
        if shortage:
            report.short_of_servers[demand.name] = shortage
    return report


def _carla_shortage(demand: Demand, cluster: Cluster) -> str | None:
    """Why a node the demand may land on could run more CARLA envs than it has servers (None: none can).

    Ray packs bundles onto a node until one of its resources runs out, so a node can end up with as many
    of them as its resources allow: each of their envs then claims a server of that node, and one that
    finds none fails (clear/envs/carla/server_slots.py). Checked for every node type that can hold one,
    for the most a node of it holds (where this packing happened to put them is one of Ray's choices)."""
    if not demand.carla_envs_per_bundle:
        return None
    need = _units(demand.bundle)
    for node_type in cluster.node_types:
        offered = _units(node_type.resources)
        if not _fits(need, offered):
            continue
        most = min((offered[name] // amount for name, amount in need.items() if amount), default=demand.count)
        held = most if demand.queued else min(most, demand.count)
        envs = held * demand.carla_envs_per_bundle
        if envs > demand.carla_servers_per_node:
            return (
                f"a {node_type.name} node can hold {held} of them x "
                f"{demand.carla_envs_per_bundle} CARLA envs = {envs}, but env.carla.servers_per_host is "
                f"{demand.carla_servers_per_node}: run {envs} servers per node (the supervisor's GPUs x "
                "--servers-per-gpu) and set it to that, or ask for more resources per bundle"
            )
    return None


def _why(demand: Demand, cluster: Cluster) -> str:
    """The first reason a demand cannot be placed: a tag no node offers, a bundle bigger than any node,
    or a resource of which the whole cluster holds less than the demand needs."""
    need = demand.bundle
    carriers = [t for t in cluster.node_types if all(t.resources.get(k, 0) > 0 for k in need)]
    if not carriers:
        offered = {k for t in cluster.node_types for k, v in t.resources.items() if v > 0}
        missing = sorted(k for k in need if k not in offered)
        if missing:
            return f"no node type offers {', '.join(map(repr, missing))}"
        return f"no single node type offers all of {sorted(need)} together"
    for name, amount in need.items():
        per_node = max(t.resources[name] for t in carriers)
        if amount > per_node:
            return f"each bundle needs {amount:g} {name!r}, the most one node offers is {per_node:g}"
    for name, amount in need.items():
        total = sum(t.resources[name] * t.max_count for t in carriers)
        needed = amount * demand.count
        if round(needed * RESOURCE_UNIT) > round(total * RESOURCE_UNIT):
            where = ", ".join(f"{t.name}: {t.max_count} x {t.resources[name]:g}" for t in carriers)
            note = f"; Ray gives {ACCELERATOR_PREFIX}* once per node" if name.startswith(ACCELERATOR_PREFIX) else ""
            return (
                f"{name!r} runs out: {demand.count} x {amount:g} = {needed:g} needed, "
                f"the cluster has {total:g} ({where}){note}"
            )
    if cluster.max_workers is not None:
        return f"the other bundles of the stage fill its nodes (or the cap max_workers={cluster.max_workers})"
    return "the other bundles of the stage fill the nodes that could hold it"


def check_stages(stages: Mapping[str, Sequence[Demand]], cluster: Cluster) -> dict[str, FitReport]:
    """``check_fit`` for each stage on its own (stages run one after another)."""
    return {stage: check_fit(stage, demands, cluster) for stage, demands in stages.items()}
