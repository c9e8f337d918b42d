"""Scheduled retraining: detect new data, rerun the pipeline, gate the new model against the champion.

    changes.py      what the data is (source checksums, `dvc status`, dvc.lock outputs) and the recorded state
    evaluation.py   one checkpoint through the fixed evaluation (lap.eval offline + closed loop)
    gate.py         the champion/challenger criteria (pure functions of two evaluations)
    lock.py         the exclusive flock that keeps two runs apart
    runner.py       the run itself: lock -> detect -> dvc repro -> register -> evaluate -> gate -> record

`lap retrain` and `python -m pipelines.retrain` call runner.run_retrain. docs/retraining.md explains the
gate's statistics and the records. Nothing is imported here.
"""
