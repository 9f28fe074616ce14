"""The dataset write_dataset_copy writes, opened by LeRobot's own LeRobotDataset (lerobot 0.4.4).

These need lerobot, so they carry the `lerobot` mark, which the default run deselects (pyproject's
addopts); run them with `pytest -m lerobot tests/test_recordings_lerobot.py` in an environment with
lerobot and what its dataset modules import. Decoding frames through LeRobot needs a video backend
that works there: torchcodec (with FFmpeg's shared libraries, Debian's libavcodec59 & co.), since
torchvision 0.29 no longer has the VideoReader that LeRobot's "pyav" backend calls.
"""

from __future__ import annotations

import numpy as np
import pytest

from fidex_graph.recordings import open_recording, write_dataset_copy
from lerobot_dataset_fixture import STATE_NAMES, VIDEO_KEY, frame_number, numbered_frame, write_lerobot_dataset

pytestmark = pytest.mark.lerobot
FPS = 30
LENGTHS = (7, 12, 9)
COLUMNS = ("observation.state.fidex", "observation.state.fidex_sigma")


@pytest.fixture(scope="module", params=["libx264", "libsvtav1"])
def written_copy(request, tmp_path_factory):
    """(copy root, the values added per episode) of a three-episode v3.0 dataset, episode 1 given values."""
    base = tmp_path_factory.mktemp(request.param)
    episodes, start = [], 0
    for length in LENGTHS:
        numbers = np.arange(start, start + length)
        episodes.append(([numbered_frame(int(n)) for n in numbers],
                         (numbers[:, None] + 0.01 * np.arange(6)).astype(np.float32)))
        start += length
    source = write_lerobot_dataset(base / "source", episodes, fps=FPS, codec=request.param)
    [episode] = open_recording(str(source), episodes="1")
    readings = episode.readings()
    added = {1: {COLUMNS[0]: readings + 0.5, COLUMNS[1]: np.full_like(readings, 0.25)}}
    write_dataset_copy(source, base / "copy", added,
                       {c: {"dtype": "float32", "shape": [6], "names": list(STATE_NAMES)} for c in COLUMNS})
    return base / "copy", added


def lerobot_dataset(root, **options):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    return LeRobotDataset("local/fidex_copy", root=root, **options)


def test_lerobot_loads_the_copy_with_its_new_columns(written_copy):
    root, added = written_copy
    dataset = lerobot_dataset(root)
    assert len(dataset) == sum(LENGTHS) and dataset.num_episodes == len(LENGTHS)
    for column in COLUMNS:
        assert dataset.features[column]["names"] == list(STATE_NAMES)
        np.testing.assert_allclose(dataset.meta.stats[column]["mean"], added[1][column].mean(0), rtol=1e-5)
    rows = dataset.hf_dataset
    for i in range(len(dataset)):
        row = rows[i]
        episode, frame = int(row["episode_index"]), int(row["frame_index"])
        for column in COLUMNS:
            if episode == 1:
                np.testing.assert_allclose(row[column].numpy(), added[1][column][frame], rtol=1e-6)
            else:
                assert np.isnan(row[column].numpy()).all()


def test_lerobot_decodes_every_frame_of_the_copy(written_copy):
    pytest.importorskip("torchcodec", reason="LeRobot 0.4.4 decodes video here only through torchcodec")
    root, _ = written_copy
    dataset = lerobot_dataset(root, video_backend="torchcodec")
    for i in range(len(dataset)):
        item = dataset[i]
        image = (item[VIDEO_KEY].permute(1, 2, 0).numpy()[..., ::-1] * 255).round().astype(np.uint8)
        assert frame_number(image) == int(item["index"]) == i


def test_open_recording_reads_a_dataset_lerobot_wrote(tmp_path):
    """LeRobot's own writer (SVT-AV1, episodes joined in one MP4), read back by fidex frame by frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    vector = {"dtype": "float32", "shape": (6,), "names": list(STATE_NAMES)}
    features = {"observation.state": vector, "action": vector,
                VIDEO_KEY: {"dtype": "video", "shape": (144, 256, 3), "names": ["height", "width", "channels"]}}
    recorder = LeRobotDataset.create("local/recorded", fps=FPS, features=features, root=tmp_path / "recorded",
                                     robot_type="so100_follower", use_videos=True)
    number = 0
    for length in LENGTHS:
        for _ in range(length):
            state = (number + 0.01 * np.arange(6)).astype(np.float32)
            recorder.add_frame({"observation.state": state, "action": state, "task": "move",
                                VIDEO_KEY: numbered_frame(number)[..., ::-1].copy()})  # LeRobot takes RGB
            number += 1
        recorder.save_episode()
    recorder.finalize()
    episodes = open_recording(str(tmp_path / "recorded"), episodes="1-2")
    for episode in episodes:
        start = sum(LENGTHS[:episode.index])
        frames = list(episode.frames())
        assert [frame_number(f.image) for f in frames] == list(range(start, start + LENGTHS[episode.index]))
        np.testing.assert_allclose([f.stamp for f in frames], np.arange(len(frames)) / FPS, atol=1e-6)
        np.testing.assert_allclose([f.readings for f in frames],
                                   np.arange(start, start + len(frames))[:, None] + 0.01 * np.arange(6), rtol=1e-6)
    assert episodes[0].reading_names == STATE_NAMES
