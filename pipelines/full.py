"""The whole CLEAR pipeline as chained stages: prep -> pretrain (-> finetune -> evaluate, to come).

Locally: ``python pipelines/full.py`` (embedded Ray, sqlite MLflow, tiny VLA, highway-env).
On a cluster: ``ray job submit --working-dir . -- python pipelines/full.py --config <cluster.yaml>``
with ``cluster.address=auto``. Each stage caches: prep reuses a dataset whose manifest matches its
config; pretrain resumes its Ray Train run from the latest checkpoint.

    python pipelines/full.py [--config pipelines/configs/full.yaml] [key=value ...]
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from clear.config import parse_stage_args
from clear.platform import ClusterConfig, connect, shutdown
from clear.platform.tracking import TrackingConfig
from pipelines.prep import PrepConfig, PrepRecipe
from pipelines.pretrain import PretrainConfig, run_pretrain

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
        self.prep.validate()
        self.pretrain.data_dir = self.prep.output_dir
        self.pretrain.validate()


def main(argv: list[str] | None = None) -> dict:
    # Every stage's config is validated here, before any stage starts.
    config = parse_stage_args(FullConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv)
    owns_ray = connect(config.cluster)
    try:
        prep = PrepRecipe(config.prep)
        prep.setup()
        manifest = prep.run()
        pretrain, checkpoint = run_pretrain(config.pretrain)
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
