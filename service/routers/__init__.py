"""HTTP routes: ``inference`` (/filter, /pose) and ``ops`` (/metrics, /healthz, /readyz, /v1/model)."""
