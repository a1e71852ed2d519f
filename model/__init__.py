"""CorrMamba, the library: network, selective scan, geometry, the filter -> pose pipeline, data, training and
evaluation. The `corrmamba` commands that use it live in ``model.commands`` (docs/architecture.md)."""
