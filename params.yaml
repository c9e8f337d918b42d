# One section per pipeline stage; validated by lap/config.py and the section modules it gathers (`lap config check`).

language_action:
  translation_step_cm: 1.0      # integer centimetres, as the reference
  rotation_step_deg: 10.0       # nearest 10 degrees, as the reference (the paper's text: 1)
  clause_order: [x, z, y, roll, pitch, yaw]
  separator: ", "
  gripper_threshold: 0.5
  window_seconds: 1.0           # 1 s of steps at each dataset's own fps
  window_steps: null
  idle_translation_cm: 1.0
  idle_rotation_deg: 10.0
  state_bins: 256
  prompt_state: false           # no state tokens in the prompt (reference: with): the policy must look for the cube
  default_alignment: flip_x     # rather than follow its own arm (docs/experiments.md "Why the models did not look for the cube")

tracking:
  enabled: true
  uri: null                     # null: $MLFLOW_TRACKING_URI, else sqlite:///<repo>/mlflow/mlflow.db
  store_dir: mlflow             # local SQLite store + artifacts/ (gitignored)
  experiment_prefix: lap        # experiments lap-pretrain, lap-finetune, ...; runs <method>-<preset>-<run_id>
  registered_model: lap-policy  # aliases champion / challenger / previous-champion
  log_system_metrics: true
  system_metrics_interval_s: 10.0
  server_host: 127.0.0.1        # `lap mlflow` / `make mlflow`
  server_port: 5000
  server_workers: 1

ray:
  address: null                 # Jobs API; null: http://<dashboard_host>:<dashboard_port> (the local head)
  dashboard_host: 127.0.0.1     # dashboard + Jobs API on loopback only
  num_cpus: null                # null: every core
  num_gpus: null
  port: 6379
  dashboard_port: 8265
  client_server_port: 10001
  temp_dir: /tmp/lap-ray
  auth_mode: auto               # auto: token auth when ~/.ray/auth_token exists; disabled only on loopback CI
  auth_token_path: null
  object_store_memory_mb: null
  start_timeout_s: 90.0

model:
  preset: tiny                  # architecture: `lap model info PRESET`; keys below override the preset
  variant: lap                  # lap | pi05_fast | pi0 | vla0 | lap_cotrain
  language_loss_weight: 0.8     # loss = flow + lambda * CE (paper: 0.8 pre-training, 0.4 fine-tuning)
  knowledge_insulation: false   # CPU default, every variant: a VLM from random weights has nothing to insulate (the paper:
                                # "not required by LAP"; docs/experiments.md "Knowledge insulation"); null: the variant's
                                # default (on for lap, pi05_fast, lap_cotrain), as the paper; full-oxe and scaling set null
  attention: sdpa               # sdpa (any device) | flex (FlexAttention block masks, GPU)
  compute_dtype: float32        # bfloat16: autocast matmuls (norms and losses stay float32)
  compile: false                # torch.compile each joint layer (GPU)
  vision:                       # the tiny preset's tower on 8-px patches, the 8x8 grid pooled to 4x4 tokens per view:
    patch_size: 8               # finer patches localize the cube (docs/experiments.md), pooling keeps the sequence as
    pool: 2                     # short as the preset's 16-px patches (16 tokens per view, nearly the same step time)

fetch:
  data_dir: data/raw            # each source lands in data/raw/<name>
  manifest: outputs/fetch/manifest.json
  sources: []                   # the embedded default needs none (it trains on the simulator's data); e.g.
  #  - name: fractal20220817_data
  #    url: gs://gresearch/robotics/fractal20220817_data/0.1.0
  #    entry: fractal20220817_data
  #    include: ["dataset_info.json", "features.json", "*-train.tfrecord-00000-of-*"]
  #    storage_options: {token: anon}
  source_set: null              # also mirror one of source_sets (the full-oxe profile sets full-oxe)
  source_sets:
    full-oxe:                   # the public RLDS copies on GCS (bridge_v2_oxe and molmoact_dataset: add your copy to sources)
      - {name: bc_z, url: gs://gresearch/robotics/bc_z/0.1.0, entry: bc_z, storage_options: {token: anon}}
      - {name: fractal20220817_data, url: gs://gresearch/robotics/fractal20220817_data/0.1.0, entry: fractal20220817_data, storage_options: {token: anon}}
      - {name: taco_play, url: gs://gresearch/robotics/taco_play/0.1.0, entry: taco_play, storage_options: {token: anon}}
      - {name: jaco_play, url: gs://gresearch/robotics/jaco_play/0.1.0, entry: jaco_play, storage_options: {token: anon}}
      - {name: furniture_bench_dataset_converted_externally_to_rlds, url: gs://gresearch/robotics/furniture_bench_dataset_converted_externally_to_rlds/0.1.0, entry: furniture_bench_dataset_converted_externally_to_rlds, storage_options: {token: anon}}
      - {name: utaustin_mutex, url: gs://gresearch/robotics/utaustin_mutex/0.1.0, entry: utaustin_mutex, storage_options: {token: anon}}
      - {name: berkeley_fanuc_manipulation, url: gs://gresearch/robotics/berkeley_fanuc_manipulation/0.1.0, entry: berkeley_fanuc_manipulation, storage_options: {token: anon}}
      - {name: fmb, url: gs://gresearch/robotics/fmb/0.0.1, entry: fmb, storage_options: {token: anon}}
      - {name: berkeley_autolab_ur5, url: gs://gresearch/robotics/berkeley_autolab_ur5/0.1.0, entry: berkeley_autolab_ur5, storage_options: {token: anon}}
      - {name: austin_buds_dataset_converted_externally_to_rlds, url: gs://gresearch/robotics/austin_buds_dataset_converted_externally_to_rlds/0.1.0, entry: austin_buds_dataset_converted_externally_to_rlds, storage_options: {token: anon}}
      - {name: austin_sailor_dataset_converted_externally_to_rlds, url: gs://gresearch/robotics/austin_sailor_dataset_converted_externally_to_rlds/0.1.0, entry: austin_sailor_dataset_converted_externally_to_rlds, storage_options: {token: anon}}
      - {name: austin_sirius_dataset_converted_externally_to_rlds, url: gs://gresearch/robotics/austin_sirius_dataset_converted_externally_to_rlds/0.1.0, entry: austin_sirius_dataset_converted_externally_to_rlds, storage_options: {token: anon}}
      - {name: viola, url: gs://gresearch/robotics/viola/0.1.0, entry: viola, storage_options: {token: anon}}
      - {name: droid, url: gs://gresearch/robotics/droid/1.0.1, entry: droid, storage_options: {token: anon}}
  chunk_mb: 8.0
  retries: 3
  rehash_existing: true
  verify_remote_checksums: true
  progress: true

data:
  mixture: sim                  # which entry of `mixtures` the stats and shards stages read
  mixtures:
    sim:                        # the embedded default: the simulator's arms (held-out arms -> eval shards)
      - {name: sim, path: data/sim, entry: sim, weight: 1.0}
    sim-tasks:                  # the same arms, one source per task: with balance_weights false each task gets an
      - {name: sim_lift, path: "data/sim/*__lift", entry: sim, weight: 1.0}     # equal share of the training rows
      - {name: sim_stack, path: "data/sim/*__stack", entry: sim, weight: 1.0}   # (the study profile: lift and stack)
    full-oxe:                   # the paper's mixture (reference oxe_magic_soup); fetch the sources into data/raw
      - {name: bc_z, path: data/raw/bc_z, entry: bc_z, weight: 0.05}
      - {name: fractal20220817_data, path: data/raw/fractal20220817_data, entry: fractal20220817_data, weight: 1.0}
      - {name: bridge_v2_oxe, path: data/raw/bridge_v2_oxe, entry: bridge_v2_oxe, weight: 1.0}
      - {name: taco_play, path: data/raw/taco_play, entry: taco_play, weight: 2.0}
      - {name: jaco_play, path: data/raw/jaco_play, entry: jaco_play, weight: 1.0}
      - {name: furniture_bench_dataset_converted_externally_to_rlds, path: data/raw/furniture_bench_dataset_converted_externally_to_rlds, entry: furniture_bench_dataset_converted_externally_to_rlds, weight: 0.05}
      - {name: utaustin_mutex, path: data/raw/utaustin_mutex, entry: utaustin_mutex, weight: 1.0}
      - {name: berkeley_fanuc_manipulation, path: data/raw/berkeley_fanuc_manipulation, entry: berkeley_fanuc_manipulation, weight: 2.0}
      - {name: fmb, path: data/raw/fmb, entry: fmb, weight: 0.05}
      - {name: berkeley_autolab_ur5, path: data/raw/berkeley_autolab_ur5, entry: berkeley_autolab_ur5, weight: 1.0}
      - {name: austin_buds_dataset_converted_externally_to_rlds, path: data/raw/austin_buds_dataset_converted_externally_to_rlds, entry: austin_buds_dataset_converted_externally_to_rlds, weight: 1.0}
      - {name: austin_sailor_dataset_converted_externally_to_rlds, path: data/raw/austin_sailor_dataset_converted_externally_to_rlds, entry: austin_sailor_dataset_converted_externally_to_rlds, weight: 1.0}
      - {name: austin_sirius_dataset_converted_externally_to_rlds, path: data/raw/austin_sirius_dataset_converted_externally_to_rlds, entry: austin_sirius_dataset_converted_externally_to_rlds, weight: 1.0}
      - {name: viola, path: data/raw/viola, entry: viola, weight: 1.0}
      - {name: droid, path: data/raw/droid, entry: droid, weight: 2.0, keep_ranges: null}  # keep_ranges: the reference's keep_ranges_1_0_1.json
      - {name: molmoact_dataset, path: data/raw/molmoact_dataset, entry: molmoact_dataset, weight: 1.0}
  entries: {}                   # your own standardization entries by name (docs/your-data.md; `lap inspect DIR --suggest`)
  balance_weights: true         # weight x training steps, then normalized (reference)
  action_horizon: 16            # H of the flow-matching chunk (the stats are taken over these chunks)
  held_out_embodiments: []      # besides episodes flagged held_out in meta/lap.json (the simulator's held-out arms)
  val_fraction: 0.0             # of the episodes, by a hash of the episode id (RLDS sources: the only rule)
  val_episodes: 5               # ... and the 5 smallest hashes of each LeRobot dataset (each arm): whole episodes,
  split_seed: 0                 # so the offline intervals resample episodes of every training arm
  block_episodes: 32            # episodes per Ray task (LeRobot); an RLDS task is one shard file
  max_skip_fraction: 0.05       # more skipped episodes than this fails the stage
  skip_invalid: false           # true: count invalid episodes as skipped instead of failing
  success_only: true            # DROID: successful episodes only

stats:
  out_dir: outputs/stats        # <source>.json, global.json, held_out/, episodes.parquet, manifest.json
  num_bins: 4096                # quantile sketch bins (error <= 2 range / 4095)
  global_method: union          # union (reference: min q01, max q99) | pooled (true mixture quantiles)
  executor: ray                 # ray: one task per block (the cluster at $RAY_ADDRESS) | local: in process
  num_cpus: null                # local Ray CPUs; null: every core
  progress: true

shards:
  out_dir: outputs/shards       # train/, val/, eval/<embodiment>/, stats/, tokenizers/, manifest.json
  work_dir: null                # null: outputs/shards.work (resume state; deleted when the stage finishes)
  stats_dir: outputs/stats      # the stats stage's out_dir
  image_size: 64                # resize-with-pad size: 64 for the CPU presets, 224 for PaliGemma
  jpeg_quality: 95
  ee_frame_prob: 0.5            # end-effector frame share (reference: 0.5; docs/experiments.md measures 0) ...
  ee_frame_needs_wrist: true    # ... among episodes with a wrist camera (reference); false: all (paper)
  use_paraphrases: true
  vqa_fraction: 0.0             # motion-prediction VQA share of the rows; 0.3 for lap_cotrain (reference pred_prob)
  vqa_wrist_prob: 0.2           # VQA frames from the wrist camera (reference: primary with p = 0.8)
  num_samples: null             # training rows; null: the most the mixture allows without repeating a step
  rows_per_shard: 8192
  rows_per_group: 256           # the loader's unit of reading and rank sharding
  rows_per_bucket: 4096         # shuffle bucket size: bounds the memory of the global shuffle
  seed: 0
  fast_vocab_size: 512          # FAST tokenizer (pi05_fast baseline), fitted on training chunks
  fast_scale: 10.0
  fast_fit_rows: 20000
  text_vocab_size: 2048         # BPE text tokenizer for the CPU presets (the model takes its size: match_tokenizer_vocab)
  text_fit_rows: 100000
  executor: ray                 # ray: tasks per block and per shard (the cluster at $RAY_ADDRESS) | local
  num_cpus: null
  progress: true

loader:
  batch_size: 32                # per rank
  num_workers: 0                # DataLoader workers that decode + collate
  prefetch_batches: 2
  seed: 0                       # per-epoch order and augmentation draws
  shuffle: true
  vqa: false                    # read the VQA rows (lap_cotrain)
  truncation: count             # count | error, for sequences longer than model.max_token_len
  augment: true                 # training split only, never VQA samples (docs/experiments.md measures it off)
  crop_scale: 0.95              # reference: random crop 95% then resize
  rotation_deg: 5.0
  brightness: 0.2
  contrast: 0.2
  saturation: 0.2
  wrist_dropout_prob: 0.1
  keep_black_prob: 0.2          # a dropped wrist image stays valid (reference random_mask_prob)

serve:
  host: 127.0.0.1               # loopback; another address needs a token (or allow_remote_without_token)
  port: 8000                    # websocket + GET /healthz on the same port (openpi's default)
  token_env: LAP_SERVE_TOKEN    # env var with the bearer token; unset: no auth. Never put the token here
  allow_remote_without_token: false
  max_message_mb: 4.0           # bigger request frames close the connection with 1009
  max_clients: 8                # more connections get HTTP 503
  idle_timeout_s: 300.0         # a connection with no valid request for this long is closed (frees its slot); null: never
  max_invalid_requests: 16      # this many bad requests in a row close the connection (1008); null: never
  max_queued_frames: 2          # received, unanswered frames per connection (websockets max_queue)
  handshake_timeout_s: 5.0      # to complete the websocket handshake (and to answer a close)
  max_pending_handshakes: 16    # one more handshake in progress drops the oldest
  keepalive_s: 10.0             # ping interval and timeout; a client that does not answer is dropped
  device: auto                  # auto: cuda when available
  compute_dtype: auto           # auto: bfloat16 on cuda, the checkpoint's on cpu
  weights_dtype: auto           # auto: bf16 weights on cuda with bf16 matmuls; bfloat16 halves the memory
  compile: false                # torch.compile the joint layers and vision tower (GPU option)
  compile_mode: default         # reduce-overhead adds CUDA graphs
  use_ema: true                 # serve the checkpoint's EMA weights
  num_steps: 10                 # Euler steps per chunk (reference: 10)
  rtc_beta: 5.0                 # real-time chunking's guidance clip (the paper's 5; 0: no guidance)
  use_cache: true               # prefix encoded once per request, denoised against its KV cache
  decode_text: false            # also return the greedy language-action text (slower)
  allow_request_decode_text: false  # may a request switch decode_text on (the most expensive path)
  max_new_tokens: 64
  default_frame: base           # prompt frame when a request has no frame_description (DROID sends none)
  jpeg_quality: 95              # must equal shards.jpeg_quality (checked): the model sees the JPEG artifacts it trained on
  seed: 0                       # server noise stream; a request may fix its own noise_seed
  max_batch_size: 1             # >1: concurrent requests run as one batch
  batch_timeout_ms: 2.0
  warmup: true                  # one inference before accepting clients
  safety:
    mode: clip                  # clip | reject (an unsafe_action error, nothing sent)
    max_step_translation_m: 0.05    # between consecutive actions, the first from the current pose
    max_step_rotation_deg: 20.0
    workspace_min: [-1.0, -1.0, -0.3]   # box for target positions, m, robot base frame
    workspace_max: [1.0, 1.0, 1.5]
  robot: null                   # joint-space serving: {model, end_effector, joints, fps, max_joint_velocity, ...}; docs/your-robot.md

sim:
  out_dir: data/sim             # <embodiment>__<task>/ LeRobot v3.0 datasets + manifest.json
  training_embodiments: [panda, sawyer, iiwa]
  held_out_embodiments: [ur5e, kinova3]   # meta/lap.json held_out: true (eval / fine-tuning only); study: all five
  tasks: [lift]                 # the study profile adds stack (and pick_place is there for your own runs)
  training_episodes: 65         # successful demos per (training arm, task): 60 to train on, 5 to validate (data.val_episodes)
  held_out_episodes: 10         # ... per (held-out arm, task): the eval shards and the fine-tuning data
  demo_noise:                   # DART: the expert's targets sent with a smooth random offset (training arms only);
    translation_m: 0.0          # off in the default: at 1 cm / 3 degrees lap's language-actions pointed the right
    rotation_deg: 0.0           # way 0.78 / 0.69 of the time (seen / held out), recorded clean 0.92 / 0.83, with
    correlation_s: 0.5          # the same closed loop (docs/experiments.md, "Demonstrator noise")
  variety:                      # per-episode training variety of the training arms (off: the nominal robots;
    grippers: {}                # docs/sim.md, "Training variety"): arm -> grippers drawn, e.g. {panda: [PandaGripper, RethinkGripper]}
    camera_offset_m: 0.0        # max |offset| of the wrist camera per axis, m (uniform)
    camera_tilt_deg: 0.0        # max tilt of the wrist camera about its x and y axes, degrees (uniform)
    link_colours: false         # jitter the rgb of the arm's links
    mount_height_m: 0.0         # max |change| of the robot's (arm and mount) height, m (uniform)
  image_size: 64                # the CPU presets train at 64x64
  fps: 10                       # control = recording rate (divides the 500 Hz physics)
  recording: {}                 # arm -> its own rate and native action convention (off: every arm at fps, in
                                # ee_absolute_base), e.g. {ur5e: {fps: 20, action_convention: ee_delta_ee}};
                                # docs/sim.md, "Rates and action conventions"
  seed: 0
  max_failure_rate: 0.2         # discarded expert failures allowed per block (counted in the manifest)
  executor: ray                 # one Ray task per (embodiment, task); the cluster when RAY_ADDRESS is set
  num_cpus: null                # local Ray: every core
  progress: true
  closed_loop:
    num_trials: 20              # seeded trials per (embodiment, task)
    actions_per_query: 4        # of each 16-step chunk: re-plan more often than the reference DROID client's 8
                                # (docs/experiments.md "Actions executed per query")
    time_limit_s: null          # null: the task's own (lift 10 s, stack and pick_place 16 s)
    seed: 1000                  # trial i starts from seed + i, the same for every policy
    num_videos: 2               # mp4s per (embodiment, task) when a video directory is given
    render: true                # false: observations without images (scripted / random policies)
    execution: osc              # osc: OSC_POSE on the end-effector targets; joint: JOINT_POSITION on IK joint targets (docs/sim.md)

evaluate:
  shards_dir: outputs/shards    # val (seen embodiments) and eval/<embodiment> (held out) splits
  pretrain_dir: outputs/pretrain      # <method>-<preset>.json manifests of the pretrain stages
  finetune_dir: outputs/finetune      # <method>-<preset>-<embodiment>-<n>.json; null: no fine-tuning curves
  methods: [lap, pi05_fast, pi0, vla0]   # compared; each needs outputs/pretrain/<method>-<preset>.json
  preset: tiny
  scaling_presets: []          # the size family (scaling curves when >= 2 are trained; the study profile trains them)
  out_dir: outputs/evaluate     # metrics.json, plots/, methods/<method>/evaluation.json, analyses.json, manifest.json
  use_ema: true
  confidence: 0.95              # Clopper-Pearson and UMAU (Vincent et al. 2024) intervals
  device: auto
  num_threads: 1                # tiny matmuls: extra threads only contend on a 2-core machine (docs/experiments.md "Threads per process")
  offline:
    max_samples_per_split: 64   # robot rows from the start of val and of each eval/<embodiment> split
    batch_size: 32
    flow_steps: 10              # Euler steps of the sampled chunks (reference: 10)
    decode_samples: 64          # greedy decodes per (split, dataset, embodiment) group (LAP variants): every row read
    decode_max_tokens: 64
    tsne_samples: 32            # answer embeddings per group for the t-SNE
    seed: 0                     # flow noise and times, and the bootstrap's draws, the same for every method
    bootstrap_resamples: 1000   # resamples of the bootstrap over episodes (the offline intervals)
  closed_loop:
    enabled: true
    seen_embodiments: [panda, sawyer, iiwa]  # every training arm (the paper: 20 trials x every task x every arm)
    unseen_embodiments: [ur5e, kinova3]      # two held-out arms (the study profile: every arm, lift + stack)
    tasks: [lift]
    seen_trials: 10             # trials per seen (arm, task); null: trials.num_trials, as the held-out pairs
    executor: ray               # trial blocks as Ray tasks, one core each (parallel closed-loop trials)
    num_cpus: null              # null: every core
    trials_per_task: 10
    trials:
      num_trials: 20            # per held-out (arm, task), as the paper
      actions_per_query: 4        # must equal sim.closed_loop's (checked; docs/experiments.md measures 2, 4 and 8)
      time_limit_s: null        # null: the task's own (lift 10 s, stack 16 s)
      seed: 100000              # trial i starts from seed + i for every method: test seeds (seed_ranges), checked
                                # against the demonstrations' seeds
      num_videos: 1             # mp4s per (embodiment, task) and method, logged to MLflow
      render: true
      execution: osc            # osc | joint (joint-position control through lap.serve.ik: docs/sim.md)
    image_size: 64              # must equal sim.image_size (checked)
    fps: 10                     # must equal sim.fps (checked)
    embodiment_fps: {}          # arm -> its own control rate (off: fps); must equal sim.recording's (checked)
    flow_steps: 10
    rtc_beta: 5.0               # rtc guidance clip of benchmarks/rtc.py's trials (serve.rtc_beta)
    frame: base
    jpeg_quality: 95            # must equal shards.jpeg_quality (checked)
    safety:                     # the policy server's limits
      mode: clip
      max_step_translation_m: 0.05
      max_step_rotation_deg: 20.0
      workspace_min: [-1.0, -1.0, -0.3]
      workspace_max: [1.0, 1.0, 1.5]
  seed_runs: []                 # more training seeds (runs of pretrain_seeds.runs), on the same trials (the seeds profile)
  seed_ranges:                  # closed-loop trial seeds by role, never mixed (docs/evaluation.md, "Three seed ranges")
    tuning: [1000, 99999]       # every lever and recipe was chosen on these (1000+, 5000-5019): never a result
    test: [100000, 199999]      # the reported tables: nothing is chosen on them
  role: test                    # test: the tables are results (trial seeds must be test seeds); tuning: a lever's run
  finetune_trials: 20           # per fine-tuned checkpoint on its target arm; null: closed_loop.trials.num_trials
  blind_expert: true            # the scripted expert planning for the nominal cube, on the same trials (needs vision?)
  sim_dir: data/sim             # trial seeds are checked against the recorded demonstrations' seeds
  tsne:
    perplexity: 30.0            # capped below (points - 1) / 3
    max_iter: 1000
    seed: 0
    neighbours: 10              # k of the seen/unseen overlap score
  progress: true

report:
  evaluate_dir: outputs/evaluate      # its manifest.json names the MLflow run the report is built from
  out_dir: outputs/report       # report.md, report.html, figures/*.png
  title: "LAP: evaluation report"
  ui_url: null                  # null: http(s) tracking URI, else http://<tracking.server_host>:<server_port>

# Training. CPU defaults, sized for ~5 minutes per method on 2 cores (docs/experiments.md measures the levers);
# the paper's values (the full-oxe profile for a GPU cluster) are in docs/training.md. Each key is documented
# in lap/config.py.
pretrain:
  executor: ray                 # ray: Ray Train TorchTrainer (the cluster at $RAY_ADDRESS); local: this process, 1 rank
  shards_dir: outputs/shards
  tokenizer_dir: null           # null: <shards_dir>/tokenizers/text
  match_tokenizer_vocab: true   # CPU presets take the tokenizer's vocabulary size
  vlm_weights: null             # HF checkpoint dir the VLM starts from (e.g. paligemma-3b-pt-224); null: random
  num_steps: 1500               # paper: 40,000
  global_batch_size: 32         # paper: 2048 (gradient accumulation fills the gap to micro x workers)
  micro_batch_size: 16          # per rank: 2 ranks x 16 = the global batch
  seed: 0
  log_every: 50
  val_every: 500                # val split and every held-out embodiment (eval/<embodiment>)
  val_batches: 4
  val_splits: null
  val_sample_steps: 10
  checkpoint_every: 500         # paper: 1000
  num_threads: 1                # per rank: two 1-thread DDP ranks use both cores
  log_checkpoint: true
  optim:
    lr: 3.0e-3                  # paper: 1e-4; tiny models from scratch: 3e-3 reaches 1e-3's loss in half the steps
    warmup_steps: 100           # paper: 5000
    schedule: cosine            # paper: constant after warmup; cosine to end_lr over the CPU run
    decay_steps: null
    end_lr: 0.0
    betas: [0.9, 0.95]
    eps: 1.0e-8
    weight_decay: 1.0e-4
    clip_grad_norm: 1.0
  ema:
    enabled: true
    decay: null                 # null: min(0.999, 1 - 5 / (num_steps - start_step)); paper: 0.999
    start_step: null            # null: a quarter of num_steps; paper: 5000
    schedule: constant          # constant | cosine_delayed (the reference's ramp)
  parallel:
    strategy: ddp               # ddp | fsdp2 (fully_shard per joint layer, DCP checkpoints)
    mixed_precision: auto       # fsdp2: bf16 on GPU, fp32 on CPU
    reshard_after_forward: true
    activation_checkpointing: false
    find_unused_parameters: null
    backend: auto
  ray:
    num_workers: 2              # 2 DDP ranks train faster than one 2-thread rank (docs/experiments.md "Throughput")
    use_gpu: false
    cpus_per_worker: 1          # Ray's reservation (the threads are num_threads): the driver keeps a budget
    storage_path: outputs/ray_results
    max_failures: 1
    num_to_keep: 2
  fault:
    at_step: null               # recovery drill: a worker exits once after this step
    rank: 0
    marker: null
  methods: [lap, pi05_fast, pi0, vla0]
  model_overrides:               # lambda: 0.8 LAP (model.language_loss_weight), 0.6 the replicated baselines (paper)
    pi05_fast: {language_loss_weight: 0.6}
    vla0: {action_horizon: 4, max_token_len: 256, language_loss_weight: 0.6}   # the 4 actions closed loop executes, as 28 digit-coded integers (reference: 10 steps at 2.5x the step time)
  scaling_method: lap
  scaling_presets: []          # the model-size study (pretrain_scaling stage): the study profile sets it
  scaling_num_steps: 1000
  out_dir: outputs/pretrain

pretrain_seeds:                 # more training seeds, <method>-seed<N> (the pretrain_seeds stage; the seeds profile), a
  runs: []                      # section of its own: adding one retrains nothing else (docs/evaluation.md, "Training seeds")

vlm_pretrain:                   # the tiny VLM pre-trained on the simulator's vision-language corpus (docs/training.md,
  runs: []                      # "VLM pre-training"); off by default: seed<N> runs, the vlm profile sets [seed0]
  out_dir: outputs/vlm_pretrain
  pretrain_dep: lap/model       # the pretrain stages depend on it (DVC order); the vlm profile: the run's folder
  shards_dir: outputs/shards    # its tokenizer is the methods': the embedding must match
  num_train_scenes: 1500        # 8 questions each
  num_held_out_scenes: 200      # never a training layout
  max_objects: 4
  num_steps: 1200
  batch_size: 32
  lr: 3.0e-3
  warmup_steps: 50
  weight_decay: 1.0e-4
  eval_batch_size: 100
  max_answer_tokens: 24
  num_threads: 2
  log_every: 50

finetune:
  executor: ray
  shards_dir: outputs/shards    # its eval/<embodiment> split is the fine-tuning data
  num_steps: 60
  global_batch_size: 16
  micro_batch_size: 8
  log_every: 10
  val_every: 30
  val_batches: 4
  checkpoint_every: 30
  optim:
    lr: 5.0e-4                  # reference (LIBERO): 5e-5
    warmup_steps: 10            # reference: 1000
  ema:
    start_step: null            # derived from num_steps, as pretrain's
  ray:
    num_workers: 2
    cpus_per_worker: 0.5
    storage_path: outputs/ray_results
  methods: [lap]
  pretrained_dir: outputs/pretrain
  target_embodiment: ur5e       # a held-out arm of sim:; null: the first held-out embodiment of the shards
  mixture: null                 # your own data: a mixture of data.mixtures to fine-tune on (docs/your-data.md)
  num_episodes: [4]             # demonstrations; more values give a data-efficiency curve
  episode_seed: 0
  language_loss_weight: 0.4     # paper: lambda 0.4 for fine-tuning
  data_dir: outputs/finetune/data
  out_dir: outputs/finetune
  lora: null                    # {rank, alpha, target_modules, dropout}: LoRA adapters only (docs/training.md)

sweep:
  grid: baseline                # baseline | pi05_fast | size | paper-baseline | paper-pi05_fast
  executor: tune                # tune: Ray Tune trials, each a TorchTrainer; local: one after another here
  num_steps: 60
  metric: val/flow_loss
  max_concurrent_trials: 1
  cpus_per_trial: 0.25
  out_dir: outputs/sweep
  grids:
    baseline:                   # paper: lr {1e-4, 5e-5} x batch {1024, 2048}
      method: lap
      axes:
        pretrain.optim.lr: [1.0e-3, 5.0e-4]
        pretrain.global_batch_size: [8, 16]
    pi05_fast:                  # paper: FAST weight {0.1, 0.4, 0.6, 0.8} x horizon {16, 32}
      method: pi05_fast
      axes:
        model.language_loss_weight: [0.1, 0.4, 0.6, 0.8]
        model.action_horizon: [16]
    size:
      method: lap
      axes:
        model.preset: [scale-s, scale-m, scale-l]
    paper-baseline:
      method: lap
      axes:
        pretrain.optim.lr: [1.0e-4, 5.0e-5]
        pretrain.global_batch_size: [1024, 2048]
    paper-pi05_fast:            # horizon 32 needs shards built with data.action_horizon: 32 (see docs/training.md)
      method: pi05_fast
      axes:
        model.language_loss_weight: [0.1, 0.4, 0.6, 0.8]
        model.action_horizon: [16, 32]

# Scheduled retraining (`lap retrain`, infra/schedule/): detect new data, rerun the pipeline, gate the new
# model (challenger) against the registered champion, promote only when every criterion passes.
# docs/retraining.md; each key is documented in lap/config.py (RetrainConfig).
retrain:
  out_dir: outputs/retrain      # state.json, decision.json, decisions/<id>.json, retrain.lock
  lock_file: null               # null: <out_dir>/retrain.lock
  refresh_stage: fetch          # forced first on every run: re-lists the sources into their manifest
  source_manifest: outputs/fetch/manifest.json
  data_stages: [fetch, sim, stats, shards]
  targets: [pretrain@lap]       # dvc repro targets; [] = the whole pipeline
  model_manifest: outputs/pretrain/lap-tiny.json
  fail_on_rejection: false      # true: a rejected challenger exits 3 (a red CI run)
  evaluation:                   # run by challenger and champion alike, in the same retrain
    shards_dir: outputs/shards
    use_ema: true
    device: auto
    num_threads: 1
    progress: true              # progress bars over the offline batches
    offline:
      max_samples_per_split: 64
      batch_size: 32
      flow_steps: 10
      decode_samples: 0
      tsne_samples: 0
      seed: 0
    closed_loop: null            # null: evaluate.closed_loop (its arms, tasks, trial counts and seeds, the tasks' time limits)
  gate:
    confidence: 0.95
    closed_loop:
      population: all
      min_success_rate: 0.0
      min_improvement: 0.0      # production: 0.05 with require_significance and >= 20 trials per arm and task
      require_significance: false
    offline:
      metrics: [seen/action_mse, unseen/action_mse]
      max_regression: 0.05      # relative, per metric
      max_value: {}

# Profiles: named override sets. `lap config check --profile NAME` validates one, `lap config profile NAME`
# prints it as `dvc exp run` arguments, `make run PROFILE=NAME` runs the pipeline with it as a DVC experiment.
profiles:
  default:
    description: the embedded default (simulator data, CPU presets); what `make run` reproduces
    set: {}
  study:
    description: >-
      the comparison at a size meant to separate the methods (docs/results.md): all five variants, every
      held-out arm, lift and stack, 100 pooled held-out trials per method, fine-tuning curves (2, 4, 8
      demonstrations) for lap and pi0; `make run PROFILE=study` (its metric files land in results/study/)
    set:
      sim.held_out_embodiments: [ur5e, kinova3, custom_panda, jaco, xarm7]
      sim.tasks: [lift, stack]
      data.mixture: sim-tasks                    # lift and stack as two sources of equal share: balanced by steps,
      data.balance_weights: false                # stack's longer episodes crowd lift out (docs/experiments.md "The study profile")
      pretrain.num_steps: 3000                   # twice the default's: each task gets the default's 1,500 steps' share
      shards.vqa_fraction: 0.3                   # the motion-prediction VQA rows lap_cotrain reads (others skip them)
      pretrain.methods: [lap, pi05_fast, pi0, vla0, lap_cotrain]
      evaluate.methods: [lap, pi05_fast, pi0, vla0, lap_cotrain]
      evaluate.closed_loop.unseen_embodiments: [ur5e, kinova3, custom_panda, jaco, xarm7]
      evaluate.closed_loop.tasks: [lift, stack]
      evaluate.closed_loop.trials.num_trials: 10   # 5 held-out arms x 2 tasks x 10 = 100 pooled trials per method
      finetune.methods: [lap, pi0]
      finetune.num_episodes: [2, 4, 8]
  seeds:
    description: >-
      the default's comparison over training seeds (docs/results.md, "Training seeds"): lap and pi05_fast with 3
      training seeds each (pi0 and vla0 with 1), each on the same test trials; the report gives each seed's
      success, the mean and spread, and every pair compared over seeds and trials; `make run PROFILE=seeds`
    set:
      pretrain_seeds.runs: [lap-seed1, lap-seed2, pi05_fast-seed1, pi05_fast-seed2]
      evaluate.seed_runs: [lap-seed1, lap-seed2, pi05_fast-seed1, pi05_fast-seed2]
      evaluate.closed_loop.seen_trials: null     # 20 per training arm, as results/seeds/ was run (the default: 10)
  vlm:
    description: >-
      the default with a pre-trained VLM: the vlm_pretrain stage trains the tiny VLM on the simulator's
      vision-language corpus (seed0), and every method's pre-training starts from its checkpoint
      (docs/training.md, "VLM pre-training"); `make run PROFILE=vlm`
    set:
      vlm_pretrain.runs: [seed0]
      vlm_pretrain.pretrain_dep: outputs/vlm_pretrain/seed0   # DVC runs vlm_pretrain before the pretrain stages
      pretrain.vlm_weights: outputs/vlm_pretrain/seed0/vlm
  scaling-cpu:
    description: >-
      the CPU model-size family (scale-s, scale-m, scale-l: token and flow validation loss against size) on the
      default's data; `make run PROFILE=scaling-cpu`
    set:
      pretrain.scaling_presets: [scale-s, scale-m, scale-l]
      evaluate.scaling_presets: [scale-s, scale-m, scale-l]
  full-oxe:
    description: >-
      the paper's LAP-3B pre-training on the OXE + DROID + MolmoAct mixture on a GPU cluster; also set
      pretrain.vlm_weights and pretrain.tokenizer_dir to your PaliGemma download and RAY_ADDRESS to the cluster
    set:
      fetch.source_set: full-oxe
      data.mixture: full-oxe
      data.block_episodes: 256
      shards.image_size: 224
      shards.num_samples: 10000000
      model.preset: lap-3b
      model.knowledge_insulation: null   # the paper's: on for lap, pi05_fast, lap_cotrain
      model.compute_dtype: bfloat16
      pretrain.match_tokenizer_vocab: false
      pretrain.num_steps: 40000
      pretrain.global_batch_size: 2048
      pretrain.micro_batch_size: 32
      pretrain.optim.lr: 1.0e-4
      pretrain.optim.warmup_steps: 5000
      pretrain.ema.start_step: 5000
      pretrain.checkpoint_every: 1000
      pretrain.val_every: 2000
      pretrain.log_every: 50
      pretrain.parallel.strategy: fsdp2
      pretrain.ray.use_gpu: true
      pretrain.ray.num_workers: 8
      pretrain.ray.cpus_per_worker: 8
  scaling:
    description: the Gemma3 4B/12B/27B scaling family on a GPU cluster (token and flow validation loss vs size)
    set:
      pretrain.scaling_presets: [lap-gemma3-4b, lap-gemma3-12b, lap-gemma3-27b]
      pretrain.scaling_num_steps: 5000
      model.knowledge_insulation: null
      model.compute_dtype: bfloat16
      pretrain.parallel.strategy: fsdp2
      pretrain.ray.use_gpu: true
      pretrain.ray.num_workers: 8
      pretrain.ray.cpus_per_worker: 8
      pretrain.global_batch_size: 256   # 8 ranks x micro-batch 2 x 16 accumulation steps
      pretrain.micro_batch_size: 2      # the 27B's activations at 2 per rank (docs/scaling.md plans)
