"""fidex_graph.recordings on recordings the tests make: LeRobotDatasets (v3.0 with several episodes per
file, v2.1), H.264 / AV1 videos and image folders, every frame checked by the number drawn into it."""

from __future__ import annotations

import hashlib
import json
import os

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from fidex_graph.recordings import DATASET_UNITS, RADIANS, RecordingError, open_recording, write_dataset_copy
from fidex_graph.recordings.lerobot_dataset import parse_episodes
from fidex_graph.recordings.lerobot_write import column_stats
from lerobot_dataset_fixture import (STATE_NAMES, VIDEO_KEY, encode_video, frame_number, numbered_frame,
                                     write_lerobot_dataset)

FPS = 30
LENGTHS = (7, 12, 9, 10, 8)  # five episodes, concatenated in one MP4 and one parquet (v3.0)
FIDEX_FEATURES = {"observation.state.fidex": {"dtype": "float32", "shape": [6], "names": list(STATE_NAMES)},
                  "observation.state.fidex_sigma": {"dtype": "float32", "shape": [6], "names": list(STATE_NAMES)}}


def first_frame(episode: int) -> int:
    return sum(LENGTHS[:episode])


def episodes_of_numbered_frames(lengths=LENGTHS):
    """(frames, states) per episode: frame k of the dataset shows number k, its state is k + 0.01 * joint."""
    episodes, start = [], 0
    for length in lengths:
        numbers = np.arange(start, start + length)
        states = (numbers[:, None] + 0.01 * np.arange(6)).astype(np.float32)
        episodes.append(([numbered_frame(int(n)) for n in numbers], states))
        start += length
    return episodes


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """{(version, codec): dataset root} for v3.0 H.264, v3.0 AV1 and v2.1 H.264 as LeRobot encodes them, and
    v3.0 "camera": H.264 with libx264's defaults (B-frames, a keyframe per episode only)."""
    base = tmp_path_factory.mktemp("datasets")
    made = {}
    for version, codec in (("v3.0", "libx264"), ("v3.0", "libsvtav1"), ("v2.1", "libx264"), ("v3.0", "camera")):
        made[version, codec] = write_lerobot_dataset(
            base / f"{version}-{codec}", episodes_of_numbered_frames(), fps=FPS, version=version,
            codec="libx264" if codec == "camera" else codec, codec_options={} if codec == "camera" else None)
    return made


def tree_digest(root) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def one_line(err: pytest.ExceptionInfo) -> str:
    message = str(err.value)
    assert "\n" not in message and message
    return message


# ------------------------------------------------------------------ datasets


@pytest.mark.parametrize("version,codec", [("v3.0", "libx264"), ("v3.0", "libsvtav1"), ("v2.1", "libx264"),
                                           ("v3.0", "camera")])
def test_dataset_episodes_decode_every_frame_in_order(datasets, version, codec):
    root = datasets[version, codec]
    episodes = open_recording(str(root), episodes="1,3-4")
    assert [e.index for e in episodes] == [1, 3, 4]
    assert [e.name for e in episodes] == ["episode_000001", "episode_000003", "episode_000004"]
    for episode in episodes:
        assert (episode.fps, episode.size, episode.frame_count) == (FPS, (256, 144), LENGTHS[episode.index])
        assert episode.reading_names == STATE_NAMES and episode.reading_units == DATASET_UNITS
        frames = list(episode.frames())
        assert [f.index for f in frames] == list(range(LENGTHS[episode.index]))
        for frame in frames:
            number = first_frame(episode.index) + frame.index
            assert frame_number(frame.image) == number
            assert frame.image.shape == (144, 256, 3) and frame.image.dtype == np.uint8
            assert frame.stamp == pytest.approx(frame.index / FPS, abs=1e-6)
            np.testing.assert_allclose(frame.readings, number + 0.01 * np.arange(6), rtol=1e-6)
        np.testing.assert_allclose(episode.readings(), np.array([f.readings for f in frames]))


def test_dataset_defaults_to_all_episodes_and_its_first_camera(datasets):
    episodes = open_recording(str(datasets["v3.0", "libx264"]))
    assert [e.index for e in episodes] == list(range(len(LENGTHS)))
    assert {e.video_key for e in episodes} == {VIDEO_KEY}
    last = episodes[-1]
    assert frame_number(next(iter(last.frames())).image) == first_frame(4)


def test_parse_episodes():
    assert parse_episodes("0,3-5") == [0, 3, 4, 5]
    assert parse_episodes(" 4, 1-2,2 ") == [1, 2, 4]
    for bad in ("", "a", "3-1", "1,,2", "-1"):
        with pytest.raises(RecordingError, match="like 0,3-5"):
            parse_episodes(bad)


def test_dataset_mistakes_give_one_clear_line(datasets, tmp_path):
    root = datasets["v3.0", "libx264"]
    with pytest.raises(RecordingError) as err:
        open_recording(str(root), episodes="2,9-10")
    assert "no episode 9-10" in one_line(err) and "episodes 0-4" in str(err.value)
    with pytest.raises(RecordingError) as err:
        open_recording(str(root), video_key="observation.images.wrist")
    assert "observation.images.wrist" in one_line(err) and VIDEO_KEY in str(err.value)
    with pytest.raises(RecordingError) as err:
        open_recording(str(root), encoders=tmp_path / "enc.jsonl")
    assert "observation.state" in one_line(err)
    with pytest.raises(RecordingError) as err:
        open_recording(str(root), fps=10)
    assert "fps" in one_line(err)

    bad_info = tmp_path / "bad"
    (bad_info / "meta").mkdir(parents=True)
    (bad_info / "meta" / "info.json").write_text("{not json")
    with pytest.raises(RecordingError) as err:
        open_recording(str(bad_info))
    assert "info.json: not valid JSON" in one_line(err)
    (bad_info / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v1.6", "fps": 30, "features": {},
                                                             "data_path": "x"}))
    with pytest.raises(RecordingError) as err:
        open_recording(str(bad_info))
    assert "v1.6 is not supported" in one_line(err)
    (bad_info / "meta" / "info.json").unlink()
    with pytest.raises(RecordingError) as err:
        open_recording(str(bad_info))
    assert "no meta/info.json" in one_line(err)


def test_a_truncated_dataset_video_fails_only_the_episodes_it_cuts(datasets, tmp_path):
    root = tmp_path / "cut"
    write_lerobot_dataset(root, episodes_of_numbered_frames(), fps=FPS)
    video = root / "videos" / VIDEO_KEY / "chunk-000" / "file-000.mp4"
    data = video.read_bytes()
    video.write_bytes(data[:int(len(data) * 0.6)])  # the index is at the front (faststart): the tail is lost
    done, failed = [], []
    for episode in open_recording(str(root)):
        try:
            assert all(frame_number(f.image) == first_frame(episode.index) + f.index for f in episode.frames())
            done.append(episode.index)
        except RecordingError as err:
            failed.append((episode.index, str(err)))
    assert done[0] == 0 and len(done) >= 2 and failed, (done, failed)
    assert all(str(video) in message and "\n" not in message and "frame" in message for _, message in failed)
    assert [i for i, _ in failed] == list(range(done[-1] + 1, len(LENGTHS)))


def test_missing_video_file_fails_its_episode_with_the_path(datasets, tmp_path):
    root = tmp_path / "v21"
    write_lerobot_dataset(root, episodes_of_numbered_frames((5, 6)), fps=FPS, version="v2.1")
    (root / "videos" / "chunk-000" / VIDEO_KEY / "episode_000001.mp4").unlink()
    first, second = open_recording(str(root))
    assert len(list(first.frames())) == 5
    with pytest.raises(RecordingError) as err:
        list(second.frames())
    assert "episode_000001.mp4: cannot open video" in one_line(err)


# ------------------------------------------------------------------ videos


def write_video(path, count, codec="libx264", options=None, start=0):
    encode_video(path, (numbered_frame(start + i) for i in range(count)), FPS, codec, options)
    return path


@pytest.mark.parametrize("name,codec,options", [
    ("camera.mp4", "libx264", {}),  # libx264's defaults: B-frames, long GOP
    ("lerobot.mp4", "libsvtav1", None),
    ("indexless.mkv", "libx264", {}),  # no frame count in the container: counted by demuxing
])
def test_video_files_decode_every_frame_with_pts_stamps(tmp_path, name, codec, options):
    video = write_video(tmp_path / name, 40, codec, options, start=100)
    [episode] = open_recording(str(video))
    assert (episode.name, episode.index, episode.fps, episode.frame_count, episode.size) == (
        video.stem, None, FPS, 40, (256, 144))
    assert episode.reading_names is None and episode.readings() is None
    frames = list(episode.frames())
    assert [f.index for f in frames] == list(range(40))
    assert [frame_number(f.image) for f in frames] == list(range(100, 140))
    np.testing.assert_allclose([f.stamp for f in frames], np.arange(40) / FPS, atol=1e-3)
    assert all(f.readings is None for f in frames)


def test_video_with_encoder_readings(tmp_path):
    video = write_video(tmp_path / "arm.mp4", 12)
    rows = [{"shoulder_pan": 0.01 * i, "elbow_flex": -0.02 * i} for i in range(12)]
    encoders = tmp_path / "enc.jsonl"
    encoders.write_text("".join(json.dumps(r) + "\n" for r in rows))
    [episode] = open_recording(str(video), encoders=encoders)
    assert episode.reading_names == ("shoulder_pan", "elbow_flex") and episode.reading_units == RADIANS
    for frame in episode.frames():
        np.testing.assert_allclose(frame.readings, [0.01 * frame.index, -0.02 * frame.index])
    encoders.write_text("".join(json.dumps(r) + "\n" for r in rows[:11]))
    with pytest.raises(RecordingError) as err:
        open_recording(str(video), encoders=encoders)
    assert "11 readings for 12 frames" in one_line(err)
    encoders.write_text("".join(json.dumps(r if i != 5 else {"gripper": 0}) + "\n" for i, r in enumerate(rows)))
    with pytest.raises(RecordingError) as err:
        open_recording(str(video), encoders=encoders)
    assert "line 6 names ['gripper']" in one_line(err)


def test_truncated_and_broken_videos_give_one_clear_line(tmp_path):
    video = write_video(tmp_path / "whole.mp4", 30)
    cut = tmp_path / "cut.mp4"  # the index is at the end of a plain MP4: a cut file cannot be opened
    cut.write_bytes(video.read_bytes()[:len(video.read_bytes()) // 2])
    with pytest.raises(RecordingError) as err:
        open_recording(str(cut))
    assert one_line(err).startswith(f"{cut}: cannot open video")

    faststart = tmp_path / "faststart.mp4"  # the index at the front: opens, then ends early
    import av
    with av.open(str(video)) as source, av.open(str(faststart), "w", options={"movflags": "faststart"}) as target:
        stream = target.add_stream_from_template(source.streams.video[0], opaque=True)
        for packet in source.demux(source.streams.video[0]):
            if packet.dts is not None:
                packet.stream = stream
                target.mux(packet)
    data = faststart.read_bytes()
    faststart.write_bytes(data[:int(len(data) * 0.6)])
    [episode] = open_recording(str(faststart))
    assert episode.frame_count == 30
    reached = []
    with pytest.raises(RecordingError) as err:
        reached.extend(f.index for f in episode.frames())
    assert 0 < len(reached) < 30 and f"after {len(reached)} of its 30 frames" in one_line(err)

    text = tmp_path / "notes.mp4"
    text.write_text("not a video")
    with pytest.raises(RecordingError) as err:
        open_recording(str(text))
    assert one_line(err).startswith(f"{text}: cannot open video")
    with pytest.raises(RecordingError) as err:
        open_recording(str(video), fps=10)
    assert "frame rate applies to images" in one_line(err)
    with pytest.raises(RecordingError) as err:
        open_recording(str(video), episodes="0")
    assert "LeRobotDataset only" in one_line(err)
    with pytest.raises(RecordingError) as err:
        open_recording(str(tmp_path / "missing.mp4"))
    assert "no such file or folder" in one_line(err)


# ------------------------------------------------------------------ images


@pytest.fixture
def image_folder(tmp_path):
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in range(12):  # frame_2 must come before frame_10
        cv2.imwrite(str(folder / f"frame_{i}.png"), numbered_frame(i))
    (folder / "notes.txt").write_text("not an image")
    return folder


def test_image_folder_and_glob(image_folder):
    [episode] = open_recording(str(image_folder), fps=10)
    assert (episode.name, episode.fps, episode.frame_count, episode.size) == ("shots", 10, 12, (256, 144))
    frames = list(episode.frames())
    assert [frame_number(f.image) for f in frames] == list(range(12))
    np.testing.assert_allclose([f.stamp for f in frames], np.arange(12) / 10)
    [matched] = open_recording(str(image_folder / "frame_1*.png"))
    assert matched.fps == 30 and matched.name == "shots"
    assert [frame_number(f.image) for f in matched.frames()] == [1, 10, 11]


def test_image_mistakes_give_one_clear_line(image_folder, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RecordingError) as err:
        open_recording(str(empty))
    assert "no images in the folder" in one_line(err)
    with pytest.raises(RecordingError) as err:
        open_recording(str(tmp_path / "nowhere" / "*.png"))
    assert "matches no files" in one_line(err)
    with pytest.raises(RecordingError) as err:
        open_recording(str(image_folder), fps=0)
    assert "positive number" in one_line(err)

    (image_folder / "frame_5.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    [episode] = open_recording(str(image_folder))
    reached = []
    with pytest.raises(RecordingError) as err:
        reached.extend(f.index for f in episode.frames())
    assert reached == [0, 1, 2, 3, 4] and "frame_5.png: cannot read image" in one_line(err)

    cv2.imwrite(str(image_folder / "frame_5.png"), numbered_frame(5, 128, 72))
    with pytest.raises(RecordingError) as err:
        list(episode.frames())
    assert "frame_5.png: 128x72 px, but the first image (frame_0.png) is 256x144" in one_line(err)


# ------------------------------------------------------------------ writing a dataset back


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_written_copy_has_the_new_columns_and_the_input_is_untouched(datasets, tmp_path, version):
    source = datasets[version, "libx264"]
    before = tree_digest(source)
    added = {}
    for episode in open_recording(str(source), episodes="1,3"):
        readings = episode.readings()
        added[episode.index] = {"observation.state.fidex": readings + 0.5,
                                "observation.state.fidex_sigma": np.full_like(readings, 0.25)}
    out = tmp_path / "copy"
    write_dataset_copy(source, out, added, FIDEX_FEATURES)
    assert tree_digest(source) == before

    info = json.loads((out / "meta" / "info.json").read_text())
    for column, feature in FIDEX_FEATURES.items():
        assert info["features"][column] == feature
    rows = pq.read_table(sorted((out / "data").rglob("*.parquet"))).to_pydict() if version == "v3.0" else {}
    if version == "v2.1":
        for part in sorted((out / "data").rglob("*.parquet")):
            for key, values in pq.read_table(part).to_pydict().items():
                rows.setdefault(key, []).extend(values)
    fidex, sigma = np.array(rows["observation.state.fidex"]), np.array(rows["observation.state.fidex_sigma"])
    state, episode_index = np.array(rows["observation.state"]), np.array(rows["episode_index"])
    given = np.isin(episode_index, [1, 3])
    np.testing.assert_allclose(fidex[given], state[given] + 0.5, rtol=1e-6)
    np.testing.assert_allclose(sigma[given], 0.25)
    assert np.isnan(fidex[~given]).all() and np.isnan(sigma[~given]).all()

    assert (out / "README.md").read_text() == (source / "README.md").read_text()
    reread = open_recording(str(out), episodes="3")[0]
    assert [frame_number(f.image) for f in reread.frames()] == list(range(first_frame(3), first_frame(4)))
    assert os.stat(reread.entry.video_file).st_nlink == 2  # hard link to the source's video
    if version == "v3.0":
        stats = json.loads((out / "meta" / "stats.json").read_text())
        np.testing.assert_allclose(stats["observation.state.fidex"]["mean"], state[given].mean(0) + 0.5, rtol=1e-5)
        assert stats["observation.state.fidex"]["count"] == [LENGTHS[1] + LENGTHS[3]]
        assert "observation.state" in stats  # the source's stats kept
        meta = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
        assert meta["stats/observation.state.fidex_sigma/count"] == [None, [LENGTHS[1]], None, [LENGTHS[3]], None]
    else:
        lines = [json.loads(line) for line in (out / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
        assert ["observation.state.fidex" in line["stats"] for line in lines] == [False, True, False, True, False]


def test_the_statistics_of_a_column_hold_each_dimension_over_its_own_frames():
    # A joint without a map is NaN in every frame; another is missing in some (an episode not smoothed).
    values = np.array([[1.0, np.nan, 4.0], [3.0, np.nan, np.nan], [5.0, np.nan, 8.0], [np.nan, np.nan, np.nan]])
    stats = column_stats(values)
    assert stats["count"] == [3]
    np.testing.assert_allclose(stats["mean"], [3.0, np.nan, 6.0])
    np.testing.assert_allclose(stats["min"], [1.0, np.nan, 4.0])
    np.testing.assert_allclose(stats["std"], [np.std([1.0, 3.0, 5.0]), np.nan, 2.0])
    np.testing.assert_allclose(stats["q50"], [3.0, np.nan, 6.0])
    assert column_stats(np.full((2, 3), np.nan)) is None


def test_write_dataset_copy_refuses_what_it_cannot_do(datasets, tmp_path):
    source = datasets["v3.0", "libx264"]
    good = {1: {"observation.state.fidex": np.zeros((LENGTHS[1], 6))}}
    features = {"observation.state.fidex": FIDEX_FEATURES["observation.state.fidex"]}
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "file").write_text("x")
    cases = [
        (taken, good, features, "exists and is not an empty folder"),
        (source / "inside", good, features, "inside the dataset"),
        (tmp_path / "a", {9: good[1]}, features, "episode 9: not in the dataset"),
        (tmp_path / "b", {1: {"observation.state.fidex": np.zeros((3, 6))}}, features, "shape (3, 6)"),
        (tmp_path / "c", good, {"observation.state": features["observation.state.fidex"]}, "already has a column"),
        (tmp_path / "d", good, {"observation.state.fidex": {"dtype": "float64", "shape": [6]}}, "float32 vectors"),
        (tmp_path / "e", {1: {"other": np.zeros((LENGTHS[1], 6))}}, features, "not among the features"),
        (taken / "file" / "copy", good, features, "cannot write the copy"),
    ]
    for out, added, feats, message in cases:
        with pytest.raises(RecordingError) as err:
            write_dataset_copy(source, out, added, feats)
        assert message in one_line(err)
        assert not out.exists() or out == taken
    assert not [p for p in [*tmp_path.iterdir(), *taken.iterdir()] if p.name.startswith(".")]  # no partial copy left behind
    empty = tmp_path / "empty"
    empty.mkdir()
    write_dataset_copy(source, empty, good, features)
    assert (empty / "meta" / "info.json").exists()


def test_episodes_travel_to_other_processes(datasets, image_folder, tmp_path):
    """Episodes hold paths and small arrays only: pickled (as for worker processes or Ray), they decode alike."""
    import pickle
    video = write_video(tmp_path / "clip.mp4", 5)
    for episode in [*open_recording(str(datasets["v3.0", "libx264"]), episodes="2"), *open_recording(str(video)),
                    *open_recording(str(image_folder))]:
        copy = pickle.loads(pickle.dumps(episode))
        assert repr(copy) == repr(episode)
        assert [frame_number(f.image) for f in copy.frames()] == [frame_number(f.image) for f in episode.frames()]
