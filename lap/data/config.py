"""The data sections: `fetch` (mirroring dataset sources), `data` (sources, mixtures, splits), `stats`,
`shards` and `loader`."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from lap.data.entry import DatasetEntry
from lap.data.table import TABLE, get_entry
from lap.sections import FieldError, Section


class FetchSource(Section):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    """Directory under data_dir the source is mirrored into, and its key in the manifest."""
    url: str = Field(min_length=1)
    """Local path or fsspec URL: gs://bucket/path, s3://bucket/path, hf://datasets/<repo>/<path>, memory://..."""
    entry: str | None = None
    """Standardization table entry (lap/data/table.py) the mirrored data is read with; None: not standardized."""
    include: tuple[str, ...] = ("*",)
    """fnmatch patterns on paths relative to url ('*' also crosses '/'): e.g. one shard plus the two json files."""
    storage_options: dict[str, Any] = {}
    """Extra fsspec filesystem arguments, e.g. {token: anon} for a public GCS bucket."""


FULL_OXE_GCS = {
    "bc_z": "0.1.0",
    "fractal20220817_data": "0.1.0",
    "taco_play": "0.1.0",
    "jaco_play": "0.1.0",
    "furniture_bench_dataset_converted_externally_to_rlds": "0.1.0",
    "utaustin_mutex": "0.1.0",
    "berkeley_fanuc_manipulation": "0.1.0",
    "fmb": "0.0.1",
    "berkeley_autolab_ur5": "0.1.0",
    "austin_buds_dataset_converted_externally_to_rlds": "0.1.0",
    "austin_sailor_dataset_converted_externally_to_rlds": "0.1.0",
    "austin_sirius_dataset_converted_externally_to_rlds": "0.1.0",
    "viola": "0.1.0",
    "droid": "1.0.1",
}
"""The full-oxe mixture's public RLDS copies on GCS, name -> version (bridge_v2_oxe and molmoact_dataset are not
there: add your copy to fetch.sources)."""


def _source_sets() -> dict[str, tuple[FetchSource, ...]]:
    gcs = "gs://gresearch/robotics"
    anon = {"token": "anon"}
    oxe = tuple(
        FetchSource(name=n, url=f"{gcs}/{n}/{v}", entry=n, storage_options=anon) for n, v in FULL_OXE_GCS.items()
    )
    return {"full-oxe": oxe}


class FetchConfig(Section):
    data_dir: str = "data/raw"
    """Each source is mirrored into data_dir/<name>."""
    manifest: str = "outputs/fetch/manifest.json"
    """Files, bytes, sha256 and episode counts per source; also the record a rerun resumes from."""
    sources: tuple[FetchSource, ...] = ()
    """What to mirror. Empty by default: the embedded default trains on the simulator's data."""
    source_set: str | None = None
    """Also mirror the named entry of `source_sets` (the full-oxe profile sets it to full-oxe)."""
    source_sets: dict[str, tuple[FetchSource, ...]] = Field(default_factory=_source_sets)
    """Named lists of sources, selectable with one scalar (`dvc exp run -S fetch.source_set=NAME`); full-oxe: the
    public GCS copies of the full-oxe mixture (FULL_OXE_GCS)."""
    chunk_mb: float = Field(8.0, gt=0)
    """Read/write block size of a transfer."""
    retries: int = Field(3, ge=0)
    """Attempts after a transient I/O error; each one resumes the partial file."""
    rehash_existing: bool = True
    """Re-hash local files that match the remote size; false trusts the sha256 in the previous manifest."""
    verify_remote_checksums: bool = True
    """Check each transfer against the checksum the remote reports (GCS md5/crc32c, S3 ETag, Hub sha256)."""
    progress: bool = True
    """Show a progress bar per source."""

    @model_validator(mode="after")
    def _unique_names(self) -> FetchConfig:
        if self.source_set is not None and self.source_set not in self.source_sets:
            raise FieldError(
                "source_set",
                f"source_set {self.source_set!r} is not one of the source_sets: {sorted(self.source_sets)}",
            )
        names = [s.name for s in self.all_sources]
        if len(set(names)) != len(names):
            raise FieldError("sources", f"source names must be unique, got {names}")
        return self

    @property
    def all_sources(self) -> tuple[FetchSource, ...]:
        """`sources` followed by the selected source set's."""
        return self.sources + (self.source_sets[self.source_set] if self.source_set else ())


# -- data / stats / shards / loader: sources and mixture, normalization statistics, shards, streaming loader


class SourceConfig(Section):
    """One dataset of a mixture."""

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    """Dataset name: its mixture key, its stats file name and the `dataset` column of its shard rows."""
    path: str = Field(min_length=1)
    """Directory, or a glob of directories: an RLDS builder directory, a LeRobot dataset, or a directory of them."""
    entry: str | DatasetEntry
    """Standardization entry the episodes are read with: the name of a built-in entry (lap/data/entries.yaml) or
    of one in `data.entries`, or an entry written out here (its name defaults to the source's)."""
    weight: float = Field(1.0, ge=0)
    """Mixture weight before balancing; 0 keeps the source out of training (its held-out episodes still go to eval)."""
    split: str = "train"
    """Split of the source that is read (RLDS dataset_info.json or LeRobot info.json)."""
    keep_ranges: str | None = None
    """Keep-ranges JSON ({key: [[start, stop], ...]}) of the steps to keep (DROID's filter); None: every step."""

    @model_validator(mode="before")
    @classmethod
    def _inline_entry_name(cls, values: Any) -> Any:
        if isinstance(values, dict) and isinstance(values.get("entry"), dict) and "name" not in values["entry"]:
            return {**values, "entry": {**values["entry"], "name": values.get("name")}}
        return values


FULL_OXE_WEIGHTS = {
    "bc_z": 0.05,
    "fractal20220817_data": 1.0,
    "bridge_v2_oxe": 1.0,
    "taco_play": 2.0,
    "jaco_play": 1.0,
    "furniture_bench_dataset_converted_externally_to_rlds": 0.05,
    "utaustin_mutex": 1.0,
    "berkeley_fanuc_manipulation": 2.0,
    "fmb": 0.05,
    "berkeley_autolab_ur5": 1.0,
    "austin_buds_dataset_converted_externally_to_rlds": 1.0,
    "austin_sailor_dataset_converted_externally_to_rlds": 1.0,
    "austin_sirius_dataset_converted_externally_to_rlds": 1.0,
    "viola": 1.0,
    "droid": 2.0,
    "molmoact_dataset": 1.0,
}
"""The paper's mixture (the reference's oxe_magic_soup), source -> weight; each is read from data/raw/<source>
with the built-in entry of its name."""


def _mixtures() -> dict[str, tuple[SourceConfig, ...]]:
    def source(name: str, path: str, entry: str) -> SourceConfig:
        return SourceConfig(name=name, path=path, entry=entry)

    oxe = tuple(SourceConfig(name=n, path=f"data/raw/{n}", entry=n, weight=w) for n, w in FULL_OXE_WEIGHTS.items())
    return {
        "sim": (source("sim", "data/sim", "sim"),),
        "sim-tasks": tuple(source(f"sim_{task}", f"data/sim/*__{task}", "sim") for task in ("lift", "stack")),
        "full-oxe": oxe,
    }


class DataConfig(Section):
    """What the stats and shards stages read, and how episodes are split; shared by both stages."""

    mixture: str = "sim"
    """Which entry of `mixtures` is used."""
    mixtures: dict[str, tuple[SourceConfig, ...]] = Field(default_factory=_mixtures)
    """Named mixtures: lists of sources with weights (sim: the simulator's arms, the held-out ones going to the eval
    shards; sim-tasks: the same arms with one source per task, lift and stack, for an equal share of each with
    balance_weights false; full-oxe: the paper's table, FULL_OXE_WEIGHTS)."""
    entries: dict[str, DatasetEntry] = {}
    """Your own standardization entries by name (schema: lap/data/entry.py, guide: docs/your-data.md), besides the
    built-in ones; `lap inspect DIR --suggest` proposes one. A name may not shadow a built-in entry."""
    balance_weights: bool = True
    """Multiply each weight by the source's training steps before normalizing (reference: true)."""
    action_horizon: int = Field(16, gt=0)
    """Steps H of the flow-matching action chunk (reference: 16); the stats are taken over these chunks."""
    held_out_embodiments: tuple[str, ...] = ()
    """Embodiments written only to evaluation shards, besides episodes flagged `held_out` in meta/lap.json."""
    val_fraction: float = Field(0.0, ge=0, lt=1)
    """Fraction of the non-held-out episodes, chosen by a hash of the episode id, that form the validation split
    (RLDS sources: the only rule)."""
    val_episodes: int = Field(5, ge=0)
    """Besides val_fraction: the episodes of each LeRobot dataset (one arm and task of the simulator) with the
    smallest split hash form the validation split, this many per dataset, so the offline metrics of every arm
    rest on whole episodes (their intervals resample episodes). RLDS sources use val_fraction only."""
    split_seed: int = 0
    """Seed of the episode hash behind the validation split."""
    block_episodes: int = Field(32, gt=0)
    """Episodes per work block (one Ray task) of a LeRobot dataset; an RLDS block is one shard file."""
    max_skip_fraction: float = Field(0.05, ge=0, le=1)
    """Most episodes of a source that may be skipped (counted by reason) before the stage fails."""
    skip_invalid: bool = False
    """Count episodes that fail validation (non-finite pose, bad image) or do not decode (a corrupt video, frame
    table or record: "unreadable") as skipped instead of failing."""
    success_only: bool = True
    """Apply each entry's success filter (DROID)."""

    @field_validator("entries", mode="before")
    @classmethod
    def _entry_names(cls, entries: Any) -> Any:
        if not isinstance(entries, dict):
            return entries
        out = {}
        for name, fields in entries.items():
            if isinstance(fields, dict):
                if fields.get("name", name) != name:
                    raise ValueError(f"entry {name!r} has name {fields['name']!r}; leave it out or make them equal")
                fields = {**fields, "name": name}
            out[name] = fields
        return out

    @model_validator(mode="after")
    def _known_mixture(self) -> DataConfig:
        if self.mixture not in self.mixtures:
            raise FieldError("mixture", f"mixture {self.mixture!r} is not one of the mixtures: {sorted(self.mixtures)}")
        shadowing = sorted(set(self.entries) & set(TABLE))
        if shadowing:
            raise FieldError(
                "entries", f"entries {shadowing} have the names of built-in entries; give yours other names"
            )
        for name, sources in self.mixtures.items():
            names = [s.name for s in sources]
            if not names or len(set(names)) != len(names):
                raise FieldError(f"mixtures.{name}", f"expected unique source names, got {names}")
            for i, source in enumerate(sources):
                if isinstance(source.entry, str) and source.entry not in self.entries and source.entry not in TABLE:
                    known = ", ".join(sorted({*TABLE, *self.entries}))
                    where = f"mixtures.{name}[{i}].entry"
                    raise FieldError(
                        where, f"({source.name}) no standardization entry {source.entry!r}; known: {known}"
                    )
        return self

    @property
    def sources(self) -> tuple[SourceConfig, ...]:
        """The sources of the selected mixture."""
        return self.mixtures[self.mixture]

    def entry_for(self, source: SourceConfig) -> DatasetEntry:
        """The standardization entry of a source: written out in it, one of `entries`, or a built-in one."""
        return source.entry if isinstance(source.entry, DatasetEntry) else get_entry(source.entry, self.entries)


class StatsConfig(Section):
    out_dir: str = "outputs/stats"
    """One <dataset>.json per source, global.json, held_out/<embodiment>.json, episodes.parquet and manifest.json."""
    num_bins: int = Field(4096, ge=16)
    """Histogram bins of the streaming quantile sketch (error <= 2 range / (bins - 1))."""
    global_method: Literal["union", "pooled"] = "union"
    """union: q01 = min of the per-dataset q01s, q99 = max of the q99s (reference); pooled: true mixture quantiles."""
    executor: Literal["ray", "local"] = "ray"
    """ray: one Ray task per block (the cluster when RAY_ADDRESS is set); local: in this process (tests, debugging)."""
    num_cpus: int | None = Field(None, ge=1)
    """CPUs of the local Ray instance; None: every core. Ignored when RAY_ADDRESS is set."""
    progress: bool = True
    """Show a progress bar over blocks."""


class ShardsConfig(Section):
    out_dir: str = "outputs/shards"
    """train/, val/, eval/<embodiment>/ Parquet shards, tokenizers/, stats/ and manifest.json."""
    work_dir: str | None = None
    """Resumable intermediate files (per-block bucket files, markers). None: `<out_dir>.work`, beside out_dir."""
    stats_dir: str = "outputs/stats"
    """What the stats stage wrote (its out_dir): the normalization statistics and the episode index."""
    image_size: int = Field(64, gt=0)
    """Images are resized with padding to image_size x image_size (64: the CPU presets; 224: PaliGemma)."""
    jpeg_quality: int = Field(95, ge=1, le=100)
    """JPEG quality of the stored images."""
    ee_frame_prob: float = Field(0.5, ge=0, le=1)
    """Probability that a sample's language-action is written in the end-effector frame (reference: 0.5)."""
    ee_frame_needs_wrist: bool = True
    """Only episodes with a wrist camera get the end-effector frame (the reference); false: every episode (paper)."""
    use_paraphrases: bool = True
    """Draw each sample's instruction among the episode's instruction and its paraphrases."""
    vqa_fraction: float = Field(0.0, ge=0, le=0.5)
    """Share of the rows that are motion-prediction VQA items, for lap_cotrain (reference pred_prob: 0.3)."""
    vqa_wrist_prob: float = Field(0.2, ge=0, le=1)
    """A VQA item shows two wrist frames with this probability, else two primary frames (reference: 0.2)."""
    num_samples: int | None = Field(None, gt=0)
    """Training robot rows. None: as many as the mixture allows without repeating a step; more repeats steps."""
    rows_per_shard: int = Field(8192, gt=0)
    """Rows per Parquet file."""
    rows_per_group: int = Field(256, gt=0)
    """Rows per Parquet row group: the loader's unit of reading and of rank sharding; divides rows_per_shard."""
    rows_per_bucket: int = Field(4096, gt=0)
    """Target rows per shuffle bucket; the number of buckets grows with the data, so memory does not."""
    seed: int = 0
    """Seed of every draw (frame, paraphrase, mixture selection, VQA, shuffle order)."""
    fast_vocab_size: int = Field(512, gt=0)
    """BPE vocabulary of the FAST tokenizer fitted on training chunks (pi05_fast baseline)."""
    fast_scale: float = Field(10.0, gt=0)
    """FAST DCT coefficient scale before rounding (max error 0.5 sqrt(H) / scale)."""
    fast_fit_rows: int = Field(20000, gt=0)
    """Training chunks the FAST tokenizer is fitted on (the first rows of the shuffled train split)."""
    text_vocab_size: int = Field(2048, gt=0)
    """Ids of the BPE text tokenizer (the tiny preset's vocab); 128 + fast_vocab_size top ids are reserved."""
    text_fit_rows: int = Field(100000, gt=0)
    """Training rows whose prompts and targets the text tokenizer is trained on."""
    text_split_digits: bool = True
    """One token per digit in the trained text tokenizer, as Gemma's; false: BPE merges whole numbers."""
    executor: Literal["ray", "local"] = "ray"
    """ray: Ray tasks per block and per output shard (the cluster when RAY_ADDRESS is set); local: this process."""
    num_cpus: int | None = Field(None, ge=1)
    """CPUs of the local Ray instance; None: every core. Ignored when RAY_ADDRESS is set."""
    progress: bool = True
    """Show progress bars."""

    @model_validator(mode="after")
    def _groups_divide_shards(self) -> ShardsConfig:
        if self.rows_per_shard % self.rows_per_group:
            raise FieldError(
                "rows_per_group",
                f"rows_per_group ({self.rows_per_group}) must divide rows_per_shard ({self.rows_per_shard})",
            )
        if self.text_vocab_size - 128 - self.fast_vocab_size < 512:
            raise FieldError(
                "text_vocab_size",
                f"text_vocab_size ({self.text_vocab_size}) must leave >= 512 learned ids beside the "
                f"128 + fast_vocab_size ({self.fast_vocab_size}) reserved ones",
            )
        return self

    @property
    def resolved_work_dir(self) -> str:
        return self.work_dir or f"{self.out_dir.rstrip('/')}.work"


class LoaderConfig(Section):
    batch_size: int = Field(32, gt=0)
    """Samples per batch on each rank."""
    num_workers: int = Field(0, ge=0)
    """torch DataLoader worker processes that decode and collate (0: in the training process)."""
    prefetch_batches: int = Field(2, ge=1)
    """Batches each worker keeps ready."""
    seed: int = 0
    """Seed of the per-epoch order and of the augmentation."""
    shuffle: bool = True
    """Permute row groups and rows within them each epoch (the shards are globally shuffled once already)."""
    vqa: bool = False
    """Read the motion-prediction VQA rows (lap_cotrain); otherwise they are skipped."""
    pad_multiple: int | None = Field(16, gt=0)
    """Pad each batch's text to its longest sequence rounded up to this multiple (padding is masked, so only its
    compute is saved: ~25% of a tiny step at 64 px). None: always to model.max_token_len (fixed shapes, what a
    compiled model wants; a compiled model always gets that)."""
    truncation: Literal["count", "error"] = "count"
    """Token sequences longer than max_token_len: cut and counted (reported), or an error."""
    augment: bool = True
    """Image augmentation on the training split (never on VQA samples)."""
    crop_scale: float = Field(0.95, gt=0, le=1)
    """Random crop to this fraction of each side, then resize back (reference: 0.95)."""
    rotation_deg: float = Field(5.0, ge=0)
    """Random rotation within +-this many degrees."""
    brightness: float = Field(0.2, ge=0)
    """Color jitter: brightness factor in [1 - b, 1 + b]."""
    contrast: float = Field(0.2, ge=0)
    """Color jitter: contrast factor in [1 - c, 1 + c]."""
    saturation: float = Field(0.2, ge=0)
    """Color jitter: saturation factor in [1 - s, 1 + s]."""
    wrist_dropout_prob: float = Field(0.1, ge=0, le=1)
    """The wrist image is blacked out with this probability (training only)."""
    keep_black_prob: float = Field(0.2, ge=0, le=1)
    """A blacked-out wrist image stays marked valid with this probability (reference random_mask_prob)."""
