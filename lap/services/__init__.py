"""Local services: the MLflow tracking server (`lap mlflow`, mlflow_server.py) and the Ray head (`lap ray ...`,
ray_cluster.py) that the stages, the tests and a person at the MLflow UI or `ray job submit` use."""
