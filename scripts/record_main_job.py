"""Write ``results/main_job.json`` from the last main-job run (``make run``) and print the README's quote of it.

Run it in the checkout that ran ``make run``, right after it (the commit recorded is that checkout's HEAD;
``--commit`` names it when the run was made in another checkout, e.g. a fresh clone timed on its own):

    python scripts/record_main_job.py [--runs runs] [--out results/main_job.json] [--command "make run"] [--commit SHA]

It reads ``<runs>/full/latest/summary.json`` (the pipeline's) and the evaluate stage's ``summary.json``.
Paste the printed block into the README in place of the old one: ``tests/test_main_job_record.py`` fails
while the README and the record disagree.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clear.atomic import write_json_atomic  # noqa: E402
from clear.eval import heldout_log  # noqa: E402
from clear.eval.main_job import main_job_record, readme_tables  # noqa: E402
from clear.runs.provenance import git_commit  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default="runs", help="the run's runs_root")
    parser.add_argument("--out", default="results/main_job.json")
    parser.add_argument("--command", default="make run", help="the command that made the run, as typed")
    parser.add_argument("--commit", default=None, help="the commit that made the run (default: this checkout's HEAD)")
    args = parser.parse_args(argv)
    pipeline_file = Path(args.runs) / "full" / "latest" / "summary.json"
    if not pipeline_file.is_file():
        parser.error(f"no finished pipeline under {args.runs}: {pipeline_file} does not exist")
    pipeline = json.loads(pipeline_file.read_text())
    if "evaluate" not in pipeline["stages"]:
        parser.error(f"{pipeline_file}: the pipeline ran no evaluate stage")
    evaluate = json.loads(Path(pipeline["stages"]["evaluate"]["outputs"]["summary"]).read_text())
    commit = args.commit or git_commit(ignore=[heldout_log.DEFAULT_PATH])
    record = main_job_record(pipeline, evaluate, args.command, commit)
    write_json_atomic(args.out, record)
    print(readme_tables(record))
    return record


if __name__ == "__main__":
    main()
