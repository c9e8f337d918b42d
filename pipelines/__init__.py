"""The DVC stages: one module per stage of dvc.yaml (`python -m pipelines.<stage> --params params.yaml`), each a thin
`run(params)` over the library in lap/ and a `main` built by pipelines/_stage.py."""
