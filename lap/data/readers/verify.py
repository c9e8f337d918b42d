"""`lap inspect --verify`: read every episode of a source with every camera frame decoded.

`lap inspect` samples a source without decoding video; a corrupt mp4 or image would only show in the
shards stage. Verification reads each episode the way the shards stage does (LeRobot: frame table and
every video frame at its timestamp; RLDS: every record with its images) and reports each failure, the
DatasetError that names dataset, episode, camera and file, then goes on with the next episode.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from lap.data.errors import DatasetError
from lap.data.readers import rlds
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.sources import detect_format, lerobot_roots


@dataclasses.dataclass
class Verification:
    """What a verification read: episodes and decoded camera frames, and every error met."""

    episodes: int = 0
    frames: int = 0
    errors: list[str] = dataclasses.field(default_factory=list)

    def lines(self) -> list[str]:
        head = f"verified: {self.episodes} episodes read, {self.frames} camera frames decoded"
        tail = [f"  error: {e}" for e in self.errors]
        return [f"{head}, {len(self.errors)} errors", *tail]


def _verify_lerobot(path: Path, out: Verification) -> None:
    for root in lerobot_roots(path):
        try:
            dataset = LeRobotDataset(root)
        except DatasetError as exc:
            out.errors.append(str(exc))
            continue
        with dataset:
            for index in range(dataset.num_episodes):
                try:
                    episode = dataset.episode(index, videos=True)
                except DatasetError as exc:
                    out.errors.append(str(exc))
                    continue
                out.episodes += 1
                out.frames += sum(len(episode[key]) for key in dataset.video_keys)


def _verify_rlds(path: Path, out: Verification) -> None:
    info, leaves = rlds.load_builder(path)
    images = [leaf.path for leaf in leaves if leaf.kind == "image" and leaf.in_steps]
    for split in rlds.split_names(path):
        for shard in rlds.list_shards(path, split, info):
            try:
                for raw in rlds.iter_shard(shard, leaves, on_bad_record=lambda _, exc: out.errors.append(str(exc))):
                    out.episodes += 1
                    out.frames += sum(len(raw.steps[key]) for key in images)
            except DatasetError as exc:  # a broken frame or a missing file: nothing further in this shard
                out.errors.append(str(exc))


def verify_source(path: str | Path) -> Verification:
    """Read every episode of the RLDS or LeRobot source at `path`, decoding all images and video frames.

    Raises DatasetError only when the source cannot be listed at all (no dataset, unreadable metadata)."""
    path, out = Path(path), Verification()
    (_verify_rlds if detect_format(path) == "rlds" else _verify_lerobot)(path, out)
    return out
