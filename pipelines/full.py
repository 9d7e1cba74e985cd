"""The whole CLEAR pipeline as chained stages: prep -> pretrain (-> finetune -> evaluate, to come).

Locally: ``python pipelines/full.py`` (embedded Ray, sqlite MLflow, tiny VLA, highway-env).
On a cluster: ``ray job submit --working-dir . -- python pipelines/full.py --config <cluster.yaml>``
with ``cluster.address=auto``. Each stage caches: prep reuses a dataset whose manifest matches its
config; pretrain resumes its Ray Train run from the latest checkpoint.

    python pipelines/full.py [--config pipelines/configs/full.yaml] [key=value ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from clear.config import load_config
from clear.platform import ClusterConfig, connect, shutdown
from clear.platform.tracking import TrackingConfig
from pipelines.prep import PrepConfig, PrepRecipe
from pipelines.pretrain import PretrainConfig, PretrainRecipe

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "full.yaml"


@dataclass
class FullConfig:
    """Stage configs; the cluster and tracking settings are shared by all stages."""

    prep: PrepConfig = field(default_factory=PrepConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    def validate(self) -> None:
        # One cluster and one MLflow store for the whole pipeline; pretrain reads what prep wrote.
        self.prep.cluster = self.pretrain.cluster = self.cluster
        self.pretrain.tracking = self.tracking
        self.pretrain.data_dir = self.prep.output_dir
        self.prep.validate()
        self.pretrain.validate()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. prep.num_routes=8")
    args = parser.parse_args(argv)
    config = load_config(FullConfig, args.config, args.overrides)  # every stage validated up front
    owns_ray = connect(config.cluster)
    try:
        prep = PrepRecipe(config.prep)
        prep.setup()
        manifest = prep.run()
        pretrain = PretrainRecipe(config.pretrain)
        status = "FAILED"
        try:
            pretrain.setup()
            checkpoint = pretrain.save_checkpoint(pretrain.train())
            status = "FINISHED"
        finally:
            pretrain.cleanup(status)
    finally:
        if owns_ray:
            shutdown()
    summary = {"dataset": str(prep.root), "samples": manifest["samples"], "splits": manifest["splits"],
               "pretrain_checkpoint": str(checkpoint), "mlflow_run": pretrain.tracker.run_id,
               "mlflow_uri": pretrain.tracker.uri}
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
