"""The whole CLEAR pipeline as chained stages: prep -> pretrain -> finetune (-> evaluate, to come).

Locally: ``python pipelines/full.py`` (embedded Ray, sqlite MLflow, tiny VLA, highway-env).
On a cluster: ``ray job submit --working-dir . -- python pipelines/full.py --config <cluster.yaml>``
with ``cluster.address=auto``. Each stage caches: prep reuses a dataset whose manifest matches its
config; pretrain and finetune resume their Ray Train runs from the latest checkpoint.

    python pipelines/full.py [--config pipelines/configs/full.yaml] [key=value ...]
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from clear.config import ConfigError, config_section, parse_stage_args
from clear.platform import ClusterConfig, connect, shutdown
from clear.platform.tracking import TrackingConfig
from pipelines.prep import PrepConfig, PrepRecipe
from pipelines.finetune import FinetuneConfig, run_finetune
from pipelines.pretrain import CHECKPOINT_FILE, PretrainConfig, run_pretrain

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "full.yaml"


@dataclass
class FullConfig:
    """Stage configs; the cluster and tracking settings are shared by all stages."""

    prep: PrepConfig = field(default_factory=PrepConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    def validate(self) -> None:
        # One cluster and one MLflow store for the whole pipeline; pretrain reads what prep wrote.
        self.prep.cluster = self.pretrain.cluster = self.finetune.cluster = self.cluster
        self.pretrain.tracking = self.finetune.tracking = self.tracking
        with config_section("prep."):
            self.prep.validate()
        self.pretrain.data_dir = self.prep.output_dir
        with config_section("pretrain."):
            self.pretrain.validate()
        self.finetune.pretrain_checkpoint = str(Path(self.pretrain.output_dir) / CHECKPOINT_FILE)
        model, env = self.pretrain.model, self.finetune.env
        if (model.image_height, model.image_width) != (env.image_height, env.image_width):
            raise ConfigError(f"config key 'finetune.env.image_height/width': {(env.image_height, env.image_width)} "
                              f"differs from the VLA's pretrain.model {(model.image_height, model.image_width)}")
        with config_section("finetune."):
            self.finetune.validate()


def main(argv: list[str] | None = None) -> dict:
    # Every stage's config is validated here, before any stage starts.
    config = parse_stage_args(FullConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv)
    owns_ray = connect(config.cluster)
    try:
        prep = PrepRecipe(config.prep)
        prep.setup()
        manifest = prep.run()
        pretrain, checkpoint = run_pretrain(config.pretrain)
        finetune, finetuned, metrics = run_finetune(config.finetune)
    finally:
        if owns_ray:
            shutdown()
    summary = {"dataset": str(prep.root), "samples": manifest["samples"], "splits": manifest["splits"],
               "pretrain_checkpoint": str(checkpoint), "pretrain_mlflow_run": pretrain.tracker.run_id,
               "finetuned_checkpoint": str(finetuned), "finetune_mlflow_run": finetune.tracker.run_id,
               "finetune_samples": int(metrics.get("samples", 0)),
               "finetune_last_update": {k: metrics[k] for k in sorted(metrics) if k.startswith("episode/")},
               "mlflow_uri": pretrain.tracker.uri}
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
