"""The verifier's batches on several cores (ProcessPool) or a Dask cluster (Dask)."""
