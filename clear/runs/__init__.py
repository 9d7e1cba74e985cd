"""The run store: stage identity, reuse, locks and status (``stages``), object-store publish and fetch
(``store``), job paths and shared-storage checks, and MLflow tracking (``tracking``)."""
