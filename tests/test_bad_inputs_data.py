"""Bad inputs at the data boundary (issue 15): each is one clear error naming the file,
the record / topic and field, and what was expected, or, where a user asks for it
(`allow_truncated`), a skip of only the damaged part with a count and a warning."""

import json
import logging
import os
import shutil
import struct

import ml_collections
import numpy as np
import pytest
from mcap_files import OPCODE_CHUNK, RECORD_HEADER, top_level_records, write_scene

from bevjax.data import common, loader, synthetic
from bevjax.data.common import DataFormatError
from bevjax.data.mcap_io import McapFormatError, McapSource
from bevjax.data.nuscenes import NuScenesSource

VERSION = synthetic.SYNTHETIC_VERSION


# ------------------------------------------------------------------ nuScenes tables
def _tables_copy(dataset: str, tmp_path) -> str:
    """A root holding a copy of the dataset's tables (the images are not read on load)."""
    root = str(tmp_path / "tables")
    shutil.copytree(os.path.join(dataset, VERSION), os.path.join(root, VERSION))
    return root


def _edit_table(root: str, table: str, edit) -> dict:
    """Apply `edit(rows)` to `table`.json; returns the record it returns (the culprit)."""
    path = os.path.join(root, VERSION, f"{table}.json")
    with open(path) as f:
        rows = json.load(f)
    culprit = edit(rows)
    with open(path, "w") as f:
        json.dump(rows, f)
    return culprit


@pytest.mark.parametrize(
    "table, field",
    [
        ("sample_annotation", "rotation"),
        ("sample_annotation", "translation"),
        ("sample_annotation", "size"),
        ("ego_pose", "rotation"),
        ("ego_pose", "translation"),
        ("calibrated_sensor", "rotation"),
        ("calibrated_sensor", "translation"),
        ("sample_data", "filename"),
        ("sample_data", "sample_token"),
        ("sample_data", "ego_pose_token"),
    ],
)
def test_a_record_without_a_field_names_table_record_and_field(
    small_synthetic_dataset, tmp_path, table, field
):
    """These were bare KeyErrors ('rotation') from deep inside the reader."""
    root = _tables_copy(small_synthetic_dataset, tmp_path)

    def drop(rows):
        del rows[2][field]
        return rows[2]

    record = _edit_table(root, table, drop)
    with pytest.raises(DataFormatError) as err:
        NuScenesSource(root, VERSION)
    message = str(err.value)
    assert f"{table}.json" in message and record["token"] in message
    assert f"has no field {field!r}" in message


@pytest.mark.parametrize(
    "table, field, value, expected",
    [
        ("ego_pose", "rotation", [1.0, 0.0, 0.0], "a non-zero quaternion"),
        ("ego_pose", "rotation", [0.0, 0.0, 0.0, 0.0], "a non-zero quaternion"),
        ("sample_annotation", "translation", [1.0, float("nan"), 0.0], "3 finite numbers"),
        ("sample_annotation", "size", "large", "3 finite numbers"),
        ("sample", "timestamp", "soon", "a finite number"),
    ],
)
def test_a_malformed_value_names_table_record_field_and_what_was_expected(
    small_synthetic_dataset, tmp_path, table, field, value, expected
):
    root = _tables_copy(small_synthetic_dataset, tmp_path)

    def set_value(rows):
        rows[1][field] = value
        return rows[1]

    record = _edit_table(root, table, set_value)
    with pytest.raises(DataFormatError, match=f"expected {expected}") as err:
        NuScenesSource(root, VERSION)
    message = str(err.value)
    assert f"{table}.json" in message and record["token"] in message and field in message


def test_a_record_that_is_not_an_object_names_its_index(small_synthetic_dataset, tmp_path):
    root = _tables_copy(small_synthetic_dataset, tmp_path)
    _edit_table(root, "instance", lambda rows: rows.insert(3, ["not", "a", "record"]))
    with pytest.raises(DataFormatError, match=r"instance\.json: record 3 is a list"):
        NuScenesSource(root, VERSION)
    root = _tables_copy(small_synthetic_dataset, tmp_path / "token")
    _edit_table(root, "sensor", lambda rows: rows[2].update(token=[2]))
    with pytest.raises(DataFormatError, match=r"sensor\.json: record 2 has token \[2\], not"):
        NuScenesSource(root, VERSION)


def _read_all(root: str) -> None:
    source = NuScenesSource(root, VERSION)
    for i in range(len(source)):
        source[i]


def test_a_non_integer_point_count_names_file_record_and_field(small_synthetic_dataset, tmp_path):
    """int('many') was a bare ValueError without a file or record."""
    root = _tables_copy(small_synthetic_dataset, tmp_path)
    record = _edit_table(
        root, "sample_annotation", lambda rows: rows[1].update(num_lidar_pts="many") or rows[1]
    )
    with pytest.raises(DataFormatError) as err:
        _read_all(root)
    message = str(err.value)
    assert "sample_annotation.json" in message and record["token"] in message
    assert "num_lidar_pts='many', expected an integer" in message


def test_a_non_integer_visibility_level_names_the_visibility_record_and_referrer(
    small_synthetic_dataset, tmp_path
):
    root = _tables_copy(small_synthetic_dataset, tmp_path)
    level = _edit_table(root, "visibility", lambda rows: rows[-1])["token"]
    _edit_table(root, "visibility", lambda rows: rows[-1].update(token="high"))
    referrers = []

    def rename(rows):
        for row in rows:
            if row.get("visibility_token") == level:
                row["visibility_token"] = "high"
                referrers.append(row["token"])

    _edit_table(root, "sample_annotation", rename)
    assert referrers
    with pytest.raises(DataFormatError) as err:
        _read_all(root)
    message = str(err.value)
    assert "visibility.json" in message and "token='high', expected an integer" in message
    assert "referenced by sample_annotation" in message and any(t in message for t in referrers)


# ------------------------------------------------------------------ MCAP detections
def test_detections_over_a_copied_log_are_merged_in_log_time_order(tmp_path):
    """The copy came first and every detection after it: a viewer or reader that streams
    the file saw the detections only after the whole log. Detections written in any
    order land in log-time order, after the input's messages of the same time."""
    from mcap.reader import make_reader

    from bevjax.data import mcap_io

    source_path = write_scene(str(tmp_path / "in.mcap"), 3)
    source = McapSource(source_path)
    times = [int(source[k]["log_time_ns"]) for k in range(3)]
    out = str(tmp_path / "out.mcap")
    box = np.array([[1.0, 2.0, 0.0, 2.0, 4.0, 1.5, 0.3, 0.0, 0.0]])
    with mcap_io.McapDetectionWriter(out, copy_from=source_path) as writer:
        for t in (times[2], times[0], times[1]):
            writer.write(t, box, [0.5], [0], np.eye(4))
    with open(out, "rb") as f:
        records = [
            (message.log_time, channel.topic)
            for _, channel, message in make_reader(f).iter_messages(log_time_order=False)
        ]
    log_times = [t for t, _ in records]
    assert log_times == sorted(log_times)
    detections = [i for i, (_, topic) in enumerate(records) if topic == mcap_io.DETECTION_TOPIC]
    assert [records[i][0] for i in detections] == times
    for i in detections:  # after every input message of its log time, before later ones
        assert all(t <= records[i][0] for t, _ in records[:i])
    with open(source_path, "rb") as f:
        assert len(records) - 3 == sum(1 for _ in make_reader(f).iter_messages())


def test_detections_without_a_copy_are_written_in_log_time_order(tmp_path):
    from mcap.reader import make_reader

    from bevjax.data import mcap_io

    out = str(tmp_path / "alone.mcap")
    box = np.array([[1.0, 2.0, 0.0, 2.0, 4.0, 1.5, 0.3, 0.0, 0.0]])
    with mcap_io.McapDetectionWriter(out) as writer:
        for t in (30, 10, 20):
            writer.write(t, box, [0.5], [0], np.eye(4))
    with open(out, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert times == [10, 20, 30]


# ------------------------------------------------------------------ JPEG
def _jpeg() -> bytes:
    """A real JPEG (opencv's encoder) of a smooth random 96x160 image."""
    rng = np.random.default_rng(0)
    image = np.repeat(np.repeat(rng.integers(0, 255, (12, 20, 3), np.uint8), 8, 0), 8, 1)
    return common.encode_jpeg(image)


def _zero_body(data: bytes) -> bytes:
    """200 bytes of the compressed data zeroed: the markers, and EOI at the end, stay."""
    middle = len(data) // 2
    return data[:middle] + bytes(200) + data[middle + 200 :]


def test_a_jpeg_with_a_corrupt_body_is_an_error_not_a_garbled_image():
    """libjpeg decodes these without failing (grey or shifted blocks) and only prints a
    warning: the decoder's corrupt-data signal, read from stderr, makes them errors."""
    data = _jpeg()
    assert common.decode_jpeg(data, name="good.jpg").shape == (96, 160, 3)
    damaged = {
        "zeroed body": _zero_body(data),
        "truncated, end marker re-appended": data[: len(data) // 2] + b"\xff\xd9",
    }
    for what, bad in damaged.items():
        assert bad.endswith(b"\xff\xd9")
        with pytest.raises(DataFormatError, match="corrupt JPEG data") as err:
            common.decode_jpeg(bad, name="cam.jpg (sample s, CAM_BACK)")
        assert str(err.value).startswith("cam.jpg (sample s, CAM_BACK): "), what


def test_a_corrupt_jpeg_file_names_file_sample_and_camera(small_synthetic_dataset, tmp_path):
    root = str(tmp_path / "copy")
    shutil.copytree(small_synthetic_dataset, root)
    source = NuScenesSource(root, VERSION)
    path = source._frames[2]["image_paths"][3]
    with open(path, "rb") as f:
        data = f.read()
    with open(path, "wb") as f:
        f.write(_zero_body(data))
    with pytest.raises(DataFormatError, match="corrupt JPEG data") as err:
        source[2]
    message = str(err.value)
    assert path in message and source.sample_tokens[2] in message and "CAM_BACK" in message


def test_a_corrupt_jpeg_in_mcap_names_file_topic_and_log_time(tmp_path):
    def damage(k, jpegs):
        return [_zero_body(j) if (k, c) == (1, 3) else j for c, j in enumerate(jpegs)]

    path = write_scene(str(tmp_path / "bad_jpeg.mcap"), 3, edit_jpegs=damage)
    source = McapSource(path)
    assert source[0]["images"].shape[0] == 6
    with pytest.raises(McapFormatError, match="corrupt JPEG data") as err:
        source[1]
    assert err.value.path == path and err.value.topic == "/CAM_BACK/image_rect_compressed"
    assert err.value.log_time == source._frames[1]["_images"]["CAM_BACK"][0]


# ------------------------------------------------------------------ image size
def _frame(h: int, w: int) -> dict:
    return {
        "images": np.full((6, h, w, 3), 7, np.uint8),
        "lidar2img": np.tile(np.eye(4, dtype=np.float32), (6, 1, 1)),
        "sample_token": "scene-0003@1533000000",
        "log_time_ns": np.int64(1533000000),
    }


def test_images_larger_than_image_hw_are_an_error_not_a_crop():
    """They were cropped to their top-left without a word (loader.py's crop/pad)."""
    data = ml_collections.ConfigDict({"image_hw": (64, 96), "resize_hw": None})
    plain = {"scale": 1.0, "flip": False}
    with pytest.raises(ValueError) as err:
        loader.prepare_frame(_frame(80, 120), data, plain)
    message = str(err.value)
    assert "scene-0003@1533000000" in message and "log time 1533000000 ns" in message
    assert "80x120" in message and "image_hw=(64, 96)" in message and "resize_hw" in message
    # Resized to fit, smaller (padded), or scaled up by the augmentation (cropped at the
    # clip's random position): as before.
    data.resize_hw = (64, 90)
    assert loader.prepare_frame(_frame(80, 120), data, plain)["images"].shape == (6, 64, 96, 3)
    data.resize_hw = None
    padded = loader.prepare_frame(_frame(48, 80), data, plain)["images"]
    assert padded.shape == (6, 64, 96, 3) and padded[:, 48:].max() == 0
    zoom = {"scale": 1.25, "flip": False, "crop": (0.5, 0.5)}
    assert loader.prepare_frame(_frame(64, 96), data, zoom)["images"].shape == (6, 64, 96, 3)


# ------------------------------------------------------------------ MCAP reader
@pytest.fixture(scope="module")
def log8(tmp_path_factory) -> str:
    """Eight keyframes, a chunk about every keyframe."""
    return write_scene(str(tmp_path_factory.mktemp("mcap") / "log8.mcap"), 8)


def _damaged_copy(src: str, dst: str, edit) -> str:
    with open(src, "rb") as f:
        data = bytearray(f.read())
    edit(data)
    with open(dst, "wb") as f:
        f.write(data)
    return dst


def _summary_records(data: bytes) -> list[tuple[int, int]]:
    """(offset, opcode) of the summary section's records (from the footer)."""
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
    footer = len(data) - 8 - RECORD_HEADER.size - 20
    records, offset = [], summary_start
    while offset < footer:
        opcode, length = RECORD_HEADER.unpack_from(data, offset)
        records.append((offset, opcode))
        offset += RECORD_HEADER.size + length
    return records


def test_a_corrupt_chunk_index_is_ignored_with_a_warning(log8, tmp_path, caplog):
    """Was a utf-8 codec error when the images were read again through the index."""

    def damage_index(data):
        offset = next(o for o, opcode in _summary_records(data) if opcode == 0x08)
        data[offset + RECORD_HEADER.size + 40] ^= 0xFF  # in its message index offsets

    path = _damaged_copy(log8, str(tmp_path / "bad_index.mcap"), damage_index)
    intact = McapSource(log8)
    with caplog.at_level(logging.WARNING):
        source = McapSource(path)
    assert any(path in r.message and "summary" in r.message for r in caplog.records)
    assert len(source) == len(intact) == 8
    for i in (0, 7):
        np.testing.assert_array_equal(source[i]["images"], intact[i]["images"])


def _chunks(path: str) -> list[tuple[int, int]]:
    with open(path, "rb") as f:
        data = f.read()
    return [(o, n) for o, opcode, n in top_level_records(data) if opcode == OPCODE_CHUNK]


def test_allow_truncated_skips_only_the_damaged_chunk(log8, tmp_path, caplog):
    """One flipped byte used to drop every keyframe after it (21 of 30 in the issue)."""
    chunks = _chunks(log8)
    assert len(chunks) >= 6
    offset, length = chunks[len(chunks) // 2]

    def flip(data):
        data[offset + RECORD_HEADER.size + length // 2] ^= 0x10

    path = _damaged_copy(log8, str(tmp_path / "flipped.mcap"), flip)
    with pytest.raises(McapFormatError, match=f"corrupt at byte {offset}.*crc") as err:
        McapSource(path)
    assert err.value.path == path and err.value.topic is not None
    intact = McapSource(log8)
    with caplog.at_level(logging.WARNING):
        partial = McapSource(path, allow_truncated=True)
    assert 6 <= len(partial) < 8 and partial.frames_lost == 8 - len(partial)
    assert str(offset) in partial.truncation_errors[path]
    assert any(
        path in r.message and f"lost {partial.frames_lost}" in r.message for r in caplog.records
    )
    # Keyframes after the damaged chunk are kept, exactly as in the intact file.
    assert partial.sample_tokens[-1] == intact.sample_tokens[-1]
    for i, token in enumerate(partial.sample_tokens):
        j = intact.sample_tokens.index(token)
        np.testing.assert_array_equal(partial[i]["images"], intact[j]["images"])
        np.testing.assert_allclose(partial[i]["lidar2img"], intact[j]["lidar2img"], rtol=1e-6)


def test_a_damaged_record_length_resumes_at_the_next_indexed_chunk(log8, tmp_path):
    offset, _ = _chunks(log8)[3]

    def damage_length(data):
        data[offset + 1 : offset + 9] = struct.pack("<Q", 2**40)

    path = _damaged_copy(log8, str(tmp_path / "length.mcap"), damage_length)
    with pytest.raises(McapFormatError, match="runs past the end of the file"):
        McapSource(path)
    partial = McapSource(path, allow_truncated=True)
    assert 6 <= len(partial) < 8
    assert partial.sample_tokens[-1] == McapSource(log8).sample_tokens[-1]


def test_a_damaged_first_chunk_says_what_was_skipped(log8, tmp_path):
    """The first chunk holds the schemas and the calibration: what is missing after
    skipping it is named, with the damage (found by the property test of test_fuzz.py:
    it was 'unknown encoding None', the schema having been in the skipped chunk)."""
    offset, length = _chunks(log8)[0]

    def flip(data):
        data[offset + RECORD_HEADER.size + length // 2] ^= 0x01

    path = _damaged_copy(log8, str(tmp_path / "first.mcap"), flip)
    with pytest.raises(McapFormatError, match="skipped as damaged") as err:
        McapSource(path, allow_truncated=True)
    assert err.value.path == path and f"byte {offset}" in str(err.value)


@pytest.mark.parametrize(
    "bit, reads_as",
    [(2, "in the middle of the data section"), (7, "the chunk index lists a chunk here")],
)
def test_a_chunk_with_a_damaged_opcode_is_not_skipped_silently(log8, tmp_path, bit, reads_as):
    """0x06 with bit 2 flipped is a Footer's opcode (reading used to stop there, strict,
    without a word: found by test_fuzz.py); with bit 7 an unknown record, which MCAP
    readers skip. Either is damage; allow_truncated keeps the keyframes not near it."""
    offset, _ = _chunks(log8)[4]

    def flip(data):
        data[offset] ^= 1 << bit

    path = _damaged_copy(log8, str(tmp_path / f"opcode{bit}.mcap"), flip)
    with pytest.raises(McapFormatError, match=reads_as) as err:
        McapSource(path)
    assert err.value.path == path and f"byte {offset}" in str(err.value)
    partial = McapSource(path, allow_truncated=True)
    intact = McapSource(log8)
    assert 5 <= len(partial) < 8 and partial.sample_tokens[-1] == intact.sample_tokens[-1]
    for i, token in enumerate(partial.sample_tokens):
        j = intact.sample_tokens.index(token)
        np.testing.assert_allclose(partial[i]["lidar2img"], intact[j]["lidar2img"], rtol=1e-6)
