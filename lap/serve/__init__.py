"""Real-time policy serving over openpi's websocket protocol (docs/serving.md).

- protocol.py: the msgpack-numpy codec (no pickle) and the error frames;
- request.py: request parsing and checks (images, 10-D state, prompt, frame);
- policy.py: the `Policy` protocol and `LapPolicy` (request -> unnormalized, safety-checked chunk), built from
  a checkpoint by `LapPolicy.from_checkpoint` (its weights, tokenizer, statistics and language_action settings);
- safety.py: finiteness, per-step translation/rotation limits and the workspace box;
- server.py: `PolicyServer` (asyncio websockets, /healthz, token, size limit, batching) and `RunningServer`;
- client.py: `PolicyClient`, `healthz`, `ping`;
- sim.py: a client (or an in-process policy) as the simulator's chunk policy;
- loading.py: `serve(checkpoint, cfg)`, what `lap serve` runs;
- untrained.py: random-weight policies of any preset (benchmarks, protocol tests).

Importing this package loads nothing heavy; import the modules you use.
"""
