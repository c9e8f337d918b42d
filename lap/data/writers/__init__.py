"""Writing robot datasets in the real formats: LeRobot v3.0 (the simulator's demonstrations), RLDS, and the
synthetic sources the tests and benchmarks generate."""
