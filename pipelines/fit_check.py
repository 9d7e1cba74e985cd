"""Check that a pipeline config's Ray bundles fit a cluster file, before renting the cluster.

    python pipelines/fit_check.py --cluster infra/ray-cluster.yaml --config infra/full_paper.yaml [key=value ...]

Every stage of ``pipelines/full.py`` is checked on its own (stages run one after another): each actor and
learner bundle must land on a node type that has its resource tags (``clear.cluster.resource_fit``).
Exit 0: everything fits; 1: a bundle does not (the report says which and why); 2: a bad file or key.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from clear.cluster.cluster_files import ClusterFileError, load_cluster
from clear.cluster.resource_fit import check_stages, pipeline_demands
from clear.config import ConfigError, load_config
from pipelines.full import DEFAULT_CONFIG, FullConfig


def main(argv: Sequence[str] | None = None) -> int:
    """``--cluster FILE`` plus a pipelines/full.py command line (``--config FILE`` and key=value ...)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cluster", required=True, help="Ray launcher YAML or KubeRay RayCluster manifest")
    parser.add_argument("--config", default=None, help="pipelines/full.py config (YAML)")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = parser.parse_args(argv)
    try:
        config = load_config(FullConfig, args.config or DEFAULT_CONFIG, args.overrides)
        cluster = load_cluster(args.cluster)
    except (ConfigError, ClusterFileError) as error:
        print(f"fit_check: {error}", file=sys.stderr)
        return 2
    reports = check_stages(pipeline_demands(config), cluster)
    for report in reports.values():
        print(report.describe())
    return 0 if all(r.ok for r in reports.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
