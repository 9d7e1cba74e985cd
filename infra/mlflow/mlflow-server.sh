#!/usr/bin/env bash
# The cluster's MLflow tracking server: runs in PostgreSQL, artifacts under one root every node reaches,
# listening on a private interface only. Used by mlflow-server.service and by tests/test_mlflow_postgres.py.
#
#   MLFLOW_BACKEND_STORE_URI      postgresql://mlflow@db-host:5432/mlflow (required; the password, if any,
#                                 from the file PGPASSFILE names, never in this URI on a shared host)
#   MLFLOW_ARTIFACTS_DESTINATION  a shared folder (NFS) or s3://bucket/prefix (required)
#   MLFLOW_HOST                   the private address to bind (default 127.0.0.1; 0.0.0.0 / :: are refused)
#   MLFLOW_PORT                   default 5000
#   MLFLOW_WORKERS                server worker processes (default 4)
#   MLFLOW_ALLOWED_HOSTS          Host headers served (default: MLFLOW_HOST and MLFLOW_HOST:MLFLOW_PORT)
#   MLFLOW                        the mlflow executable (default: mlflow on PATH)
#   MLFLOW_SERVER_ENABLE_JOB_EXECUTION  MLflow's server jobs (default here: false, none are used)
set -euo pipefail

: "${MLFLOW_BACKEND_STORE_URI:?set MLFLOW_BACKEND_STORE_URI=postgresql://user@db-host:5432/mlflow}"
: "${MLFLOW_ARTIFACTS_DESTINATION:?set MLFLOW_ARTIFACTS_DESTINATION to a shared folder or s3://bucket/prefix}"
host="${MLFLOW_HOST:-127.0.0.1}"
port="${MLFLOW_PORT:-5000}"

case "$host" in
  0.0.0.0 | :: | "*" | "")
    echo "mlflow-server: refusing MLFLOW_HOST='$host': bind one private interface (the cluster network)" >&2
    exit 2 ;;
esac
case "$MLFLOW_BACKEND_STORE_URI" in
  postgresql://* | postgresql+psycopg2://*) ;;
  *)
    echo "mlflow-server: MLFLOW_BACKEND_STORE_URI must be postgresql://...; got '${MLFLOW_BACKEND_STORE_URI%%://*}://...'" >&2
    exit 2 ;;
esac

# CLEAR schedules no MLflow server jobs (GenAI judges, prompt optimisation); left on, MLflow 3.18 starts
# eight huey consumer processes beside the server, seen eating CPU on a 2-core machine.
export MLFLOW_SERVER_ENABLE_JOB_EXECUTION="${MLFLOW_SERVER_ENABLE_JOB_EXECUTION:-false}"

# --serve-artifacts: clients upload and download through the server (mlflow-artifacts:/), so learner and
# simulator nodes need no credentials for the artifact store, only the route to this address.
exec "${MLFLOW:-mlflow}" server \
  --backend-store-uri "$MLFLOW_BACKEND_STORE_URI" \
  --serve-artifacts \
  --artifacts-destination "$MLFLOW_ARTIFACTS_DESTINATION" \
  --host "$host" \
  --port "$port" \
  --workers "${MLFLOW_WORKERS:-4}" \
  --allowed-hosts "${MLFLOW_ALLOWED_HOSTS:-$host,$host:$port}"
