"""nuScenes tables and MCAP: same frames from both, splits, devkit rules, clear errors."""

import json
import math
import os
import shutil
import zlib

import numpy as np
import pytest
from mcap_files import OPCODE_DATA_END, top_level_records, write_scene

from bevjax.data import common, mcap_io, splits, synthetic
from bevjax.data.common import DataFormatError
from bevjax.data.mcap_io import McapFormatError, McapSource
from bevjax.data.nuscenes import NuScenesSource
from bevjax.poses import make_transform, quat_to_matrix, yaw_of, yaw_to_quat

VERSION = synthetic.SYNTHETIC_VERSION


@pytest.fixture(scope="module")
def dataset(small_synthetic_dataset):
    return small_synthetic_dataset


def _assert_same_frames(a: dict, b: dict, what: str) -> None:
    np.testing.assert_array_equal(a["images"], b["images"], err_msg=what)
    np.testing.assert_allclose(a["lidar2img"], b["lidar2img"], rtol=1e-5, atol=1e-3, err_msg=what)
    np.testing.assert_allclose(a["bev2global"], b["bev2global"], atol=1e-6, err_msg=what)
    np.testing.assert_allclose(a["ego_translation"], b["ego_translation"], atol=1e-6, err_msg=what)
    np.testing.assert_allclose(a["can_bus"], b["can_bus"], atol=1e-4, err_msg=what)
    assert a["timestamp"] == pytest.approx(b["timestamp"], abs=1e-6), what
    assert a["scene_id"] == b["scene_id"] and a["sample_token"] == b["sample_token"], what
    ga, gb = a["gt_boxes"].astype(np.float64), b["gt_boxes"].astype(np.float64)
    assert ga.shape == gb.shape and ga.shape[0] > 0, what
    np.testing.assert_allclose(ga[:, :6], gb[:, :6], atol=1e-4, err_msg=what)
    np.testing.assert_allclose(np.cos(ga[:, 6] - gb[:, 6]), 1.0, atol=1e-6, err_msg=what)
    np.testing.assert_allclose(ga[:, 7:], gb[:, 7:], atol=1e-4, err_msg=what)  # NaN == NaN
    for key in ("gt_labels", "gt_attrs", "gt_visibility", "gt_num_pts"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=f"{what} {key}")


@pytest.mark.parametrize("bev_frame", ["ego", "lidar"])
def test_nuscenes_and_mcap_give_the_same_frames(dataset, bev_frame):
    nus = NuScenesSource(dataset, VERSION, bev_frame=bev_frame)
    mc = McapSource(os.path.join(dataset, "mcap"), bev_frame=bev_frame)
    assert len(nus) == len(mc) == 6
    np.testing.assert_array_equal(nus.scene_ids, mc.scene_ids)
    for i in range(len(nus)):
        _assert_same_frames(nus[i], mc[i], f"{bev_frame} frame {i}")
    frame = nus[1]
    assert frame["images"].shape == (6, 90, 160, 3) and frame["images"].dtype == np.uint8
    assert frame["lidar2img"].dtype == np.float32 and frame["can_bus"].shape == (18,)
    assert frame["timestamp"] == pytest.approx(0.5, abs=0.01)
    assert np.isnan(frame["gt_boxes"][:, 7:]).sum() < frame["gt_boxes"][:, 7:].size


def test_lidar_and_ego_frames_agree(dataset):
    ego = NuScenesSource(dataset, VERSION, bev_frame="ego")[2]
    lidar = NuScenesSource(dataset, VERSION, bev_frame="lidar")[2]
    lidar2ego = np.linalg.inv(ego["bev2global"]) @ lidar["bev2global"]
    np.testing.assert_allclose(lidar2ego, synthetic._lidar2ego(), atol=1e-9)
    np.testing.assert_allclose(
        lidar["lidar2img"], ego["lidar2img"] @ lidar2ego, rtol=1e-5, atol=1e-3
    )
    centres = np.concatenate([lidar["gt_boxes"][:, :3], np.ones((len(lidar["gt_boxes"]), 1))], 1)
    np.testing.assert_allclose((centres @ lidar2ego.T)[:, :3], ego["gt_boxes"][:, :3], atol=1e-4)
    # The LiDAR frame is turned -90 deg, so headings in it are 90 deg larger.
    np.testing.assert_allclose(
        np.cos(lidar["gt_boxes"][:, 6] - ego["gt_boxes"][:, 6] - math.pi / 2), 1, atol=1e-5
    )


def test_devkit_velocity_rule():
    a, b = np.array([0.0, 0, 0]), np.array([3.0, 4, 0])
    np.testing.assert_allclose(common.devkit_velocity([a, b], [0.0, 1.0], True, True), [3, 4, 0])
    np.testing.assert_allclose(
        common.devkit_velocity([a, b], [0.0, 2.5], True, True), [1.2, 1.6, 0]
    )
    assert np.all(np.isnan(common.devkit_velocity([a, b], [0.0, 3.5], True, True)))  # > 2 x 1.5
    assert np.all(np.isnan(common.devkit_velocity([a, b], [0.0, 2.0], False, True)))  # > 1.5
    np.testing.assert_allclose(common.devkit_velocity([a, b], [0.0, 1.0], True, False), [3, 4, 0])
    assert np.all(np.isnan(common.devkit_velocity([a, a], [0.0, 0.0], False, False)))


def test_velocity_in_frames_is_centre_difference(dataset):
    source = NuScenesSource(dataset, VERSION, bev_frame="ego")
    f0, f1, f2 = source[0], source[1], source[2]
    inst = set(f0["gt_instance"]) & set(f1["gt_instance"]) & set(f2["gt_instance"])
    assert inst
    k = sorted(inst)[0]

    def world(frame):
        m = list(frame["gt_instance"]).index(k)
        p = frame["bev2global"] @ np.append(frame["gt_boxes"][m, :3].astype(np.float64), 1.0)
        return p[:3], m

    (p0, _), (_, m1), (p2, _) = world(f0), world(f1), world(f2)
    v_world = (p2 - p0) / (f2["timestamp"] - f0["timestamp"])
    v_bev = f1["bev2global"][:3, :3].T @ v_world
    np.testing.assert_allclose(f1["gt_boxes"][m1, 7:9], v_bev[:2], atol=2e-3)


def test_can_bus_from_poses_hand_case():
    def pose(x, y, yaw):
        return make_transform(quat_to_matrix(yaw_to_quat(yaw)), np.array([x, y, 0.0]))

    poses = np.stack([pose(0, 0, 0), pose(1, 0, 0), pose(2, 1, 0.5), pose(9, 9, 0)])
    can = common.can_bus_vectors(poses, np.array([0.0, 0.5, 1.0, 0.0]), np.array([0, 0, 0, 1]))
    np.testing.assert_allclose(can[0], 0)
    np.testing.assert_allclose(can[3], 0)  # a new scene starts
    np.testing.assert_allclose(can[1, :7], [1, 0, 0, 1, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(can[1, 13:16], [2, 0, 0], atol=1e-6)
    R = quat_to_matrix(yaw_to_quat(0.5))
    np.testing.assert_allclose(can[2, :3], R.T @ [1, 1, 0], atol=1e-6)
    np.testing.assert_allclose(can[2, 3:7], yaw_to_quat(0.5), atol=1e-6)
    np.testing.assert_allclose(can[2, 16:18], [0.5, math.degrees(0.5)], atol=1e-5)
    np.testing.assert_allclose(can[2, 12], 1.0, atol=1e-6)  # 0.5 rad in 0.5 s
    v1, v2 = np.array([2.0, 0, 0]), np.array([2.0, 2, 0])
    np.testing.assert_allclose(can[2, 7:10], R.T @ (v2 - v1) / 0.5, atol=1e-5)


def test_pose_interpolation_slerps():
    def pose(x, yaw):
        return make_transform(quat_to_matrix(yaw_to_quat(yaw)), np.array([x, 0.0, 0.0]))

    times = np.array([0, 100, 200], np.int64)
    poses = np.stack([pose(0, 0.0), pose(10, 1.0), pose(20, 3.0)])
    mid = mcap_io.interpolate_pose(times, poses, 125)
    np.testing.assert_allclose(mid[:3, 3], [12.5, 0, 0], atol=1e-9)
    np.testing.assert_allclose(mid, pose(12.5, 1.5), atol=1e-9)
    np.testing.assert_allclose(mcap_io.interpolate_pose(times, poses, 100), poses[1])


def test_splits(dataset, tmp_path):
    official = splits.official_splits()
    assert len(official["train"]) == 700 and len(official["val"]) == 150
    assert official["mini_val"] == ("scene-0103", "scene-0916") and len(official["mini_train"]) == 8
    names = ["scene-0103", "scene-0061", "scene-0916", "scene-0553"]
    root = str(tmp_path)
    assert splits.split_scene_names(root, "v1.0-mini", "val", names) == ["scene-0103", "scene-0916"]
    assert splits.split_scene_names(root, "v1.0-mini", "train", names) == [
        "scene-0061",
        "scene-0553",
    ]
    assert splits.split_scene_names(
        root, "v1.0-trainval", "train", ["scene-0001", "scene-0003"]
    ) == ["scene-0001"]
    other = [f"scene-{i:04d}" for i in range(10)]
    assert splits.split_scene_names(root, "v2-other", "val", other) == ["scene-0008", "scene-0009"]
    with pytest.raises(ValueError, match="unknown split 'bogus'"):
        splits.split_scene_names(root, "v2-other", "bogus", other)
    with open(os.path.join(root, "splits.json"), "w") as f:
        json.dump({"val": ["scene-0001"], "train": ["scene-0000"]}, f)
    assert splits.split_scene_names(root, "v1.0-trainval", "val", other) == ["scene-0001"]
    # The generator wrote the deterministic split; sources honour it.
    val = NuScenesSource(dataset, VERSION, split="val")
    train = NuScenesSource(dataset, VERSION, split="train")
    assert set(val.scene_ids) == {1} and set(train.scene_ids) == {0}


def _copy(dataset, tmp_path):
    root = str(tmp_path / "copy")
    shutil.copytree(dataset, root)
    return root


def test_corrupt_jpeg_names_file_and_sample(dataset, tmp_path):
    root = _copy(dataset, tmp_path)
    source = NuScenesSource(root, VERSION)
    frame_meta = source._frames[1]
    path = frame_meta["image_paths"][2]
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[: len(data) // 2])
    with pytest.raises(DataFormatError) as err:
        source[1]
    assert path in str(err.value) and frame_meta["sample_token"] in str(err.value)
    assert "CAM_FRONT_LEFT" in str(err.value)
    with open(path, "wb") as f:
        f.write(b"\xff\xd8" + b"garbage" * 40 + b"\xff\xd9")
    with pytest.raises(DataFormatError, match="cannot decode"):
        source[1]


def test_missing_image_names_file_and_sample(dataset, tmp_path):
    root = _copy(dataset, tmp_path)
    source = NuScenesSource(root, VERSION)
    path = source._frames[0]["image_paths"][0]
    os.remove(path)
    with pytest.raises(DataFormatError, match="missing image file") as err:
        source[0]
    assert path in str(err.value) and source.sample_tokens[0] in str(err.value)


def test_missing_token_names_table_and_referrer(dataset, tmp_path):
    root = _copy(dataset, tmp_path)
    table = os.path.join(root, VERSION, "sample_annotation.json")
    rows = json.load(open(table))
    rows[3]["instance_token"] = "feedfacefeedface"
    json.dump(rows, open(table, "w"))
    with pytest.raises(DataFormatError) as err:
        NuScenesSource(root, VERSION)
    message = str(err.value)
    assert (
        "instance.json" in message and "feedfacefeedface" in message and rows[3]["token"] in message
    )


def test_a_cycle_in_the_sample_chain_is_an_error_not_a_hang(dataset, tmp_path):
    """A `next` pointing back at an earlier sample of the scene used to loop forever."""
    root = _copy(dataset, tmp_path)
    table = os.path.join(root, VERSION, "sample.json")
    rows = json.load(open(table))
    scene_token = rows[0]["scene_token"]
    chain = [r for r in rows if r["scene_token"] == scene_token]
    first = next(r for r in chain if not r["prev"])
    last = next(r for r in chain if not r["next"])
    last["next"] = first["token"]
    json.dump(rows, open(table, "w"))
    with pytest.raises(DataFormatError, match="has a cycle") as err:
        NuScenesSource(root, VERSION)
    assert "sample.json" in str(err.value) and first["token"] in str(err.value)


def test_truncated_mcap(tmp_path):
    config = synthetic.WorldConfig(image_scale=0.1, samples_per_scene=4)
    scene = synthetic.make_scene(2, 1, config)
    complete = str(tmp_path / "full.mcap")
    writer = mcap_io.SceneMcapWriter(complete, scene, 4, chunk_size=8 * 1024)  # many chunks
    for k, (r, jpegs) in enumerate(_render(scene, 4)):
        writer.write_sample(k, r, jpegs)
    writer.close()
    full = McapSource(complete)
    assert len(full) == 4
    path = str(tmp_path / "cut.mcap")
    data = open(complete, "rb").read()
    open(path, "wb").write(data[: int(len(data) * 0.6)])
    with pytest.raises(McapFormatError) as err:
        McapSource(path)
    message = str(err.value)
    assert path in message and "topic /" in message and "log time" in message
    assert err.value.topic is not None and err.value.log_time is not None
    partial = McapSource(path, allow_truncated=True)
    assert 0 < len(partial) < len(full)
    assert partial.frames_lost == len(full) - len(partial)
    for i in range(len(partial)):
        np.testing.assert_array_equal(partial[i]["images"], full[i]["images"])
        np.testing.assert_allclose(partial[i]["lidar2img"], full[i]["lidar2img"], rtol=1e-6)


def _render(scene, n):
    renderer = synthetic.Renderer(scene.rig)
    out = []
    for k in range(n):
        r = synthetic.render_sample(scene, k, renderer)
        out.append((r, [synthetic.encode_jpeg(im) for im in r.images]))
    return out


def test_lower_case_topics_and_detection_writer(tmp_path):
    config = synthetic.WorldConfig(image_scale=0.1, samples_per_scene=2)
    scene = synthetic.make_scene(2, 0, config)
    rendered = _render(scene, 2)
    paths = {}
    for lower in (False, True):
        paths[lower] = str(tmp_path / f"lower{lower}.mcap")
        writer = mcap_io.SceneMcapWriter(paths[lower], scene, 2, lower_case=lower)
        for k, (r, jpegs) in enumerate(rendered):
            writer.write_sample(k, r, jpegs)
        writer.close()
    upper, lower = McapSource(paths[False]), McapSource(paths[True])
    assert len(upper) == len(lower) == 2
    for i in range(2):
        _assert_same_frames(upper[i], lower[i], f"case frame {i}")

    # Detections: write the GT as detections over a copy of the input, read them back.
    out = str(tmp_path / "detections.mcap")
    frame = upper[1]
    boxes = frame["gt_boxes"][:5].astype(np.float64)
    labels = frame["gt_labels"][:5]
    with mcap_io.McapDetectionWriter(out, copy_from=paths[False]) as writer:
        writer.write(
            int(frame["log_time_ns"]), boxes, np.linspace(0.9, 0.5, 5), labels, frame["bev2global"]
        )
    copied = McapSource(out)
    assert len(copied) == 2
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(out, "rb") as f:
        updates = [
            m.decoded_message
            for m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[mcap_io.DETECTION_TOPIC]
            )
        ]
    assert len(updates) == 1 and len(updates[0].entities) == 1
    entity = updates[0].entities[0]
    meta = {kv.key: kv.value for kv in entity.metadata}
    assert meta["classes"].split(",") == [common.CLASS_NAMES[i] for i in labels]
    back = mcap_io._entity_boxes(
        type(entity)(
            id="x",
            metadata=[type(entity.metadata[0])(key="detection_name", value="car")],
            cubes=entity.cubes,
        )
    )
    global2bev = np.linalg.inv(frame["bev2global"])
    for b, box in zip(back, boxes, strict=True):
        centre = global2bev @ np.append(b["translation"], 1.0)
        np.testing.assert_allclose(centre[:3], box[:3], atol=1e-4)
        np.testing.assert_allclose(b["size_wlh"], box[3:6], atol=1e-5)
        yaw = yaw_of(global2bev[:3, :3] @ b["rotation"])
        assert math.cos(yaw - box[6]) == pytest.approx(1.0, abs=1e-6)
    assert len(entity.texts) == 5 and entity.texts[0].text.startswith(common.CLASS_NAMES[labels[0]])


def _rewrite(src: str, dst: str, keep=lambda channel, message: True, edit=None) -> None:
    """Copy an MCAP file message by message, dropping or editing some messages."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        writer = Writer(f_out)
        writer.start()
        schemas, channels = {}, {}
        for schema, channel, message in make_reader(f_in).iter_messages(log_time_order=False):
            if not keep(channel, message):
                continue
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id]
                )
            data = edit(channel, message.data) if edit else message.data
            writer.add_message(channels[channel.id], message.log_time, data, message.publish_time)
        writer.finish()


def test_detection_writer_refuses_what_a_viewer_would_show_wrong(tmp_path):
    """Label -1 (drawn as a traffic cone), a score of 1.5, NaN or empty boxes: refused,
    naming the detection; a box masked out by `valid` is not checked."""
    boxes = np.tile(np.array([[5.0, 1.0, 0.5, 2.0, 4.5, 1.6, 0.3, 1.0, 0.0]]), (3, 1))
    scores, labels = np.array([0.9, 0.8, 0.7]), np.array([0, 1, 2])
    cases = {
        "a label outside": dict(labels=np.array([0, -1, 2])),
        "a score outside": dict(scores=np.array([0.9, 1.5, 0.7])),
        "a non-finite box": dict(boxes=np.where(np.arange(9) == 0, np.nan, boxes)),
        "without positive size": dict(boxes=boxes * np.r_[1, 1, 1, 0, 1, 1, 1, 1, 1]),
    }
    for message, change in cases.items():
        args = {"boxes": boxes, "scores": scores, "labels": labels, **change}
        with mcap_io.McapDetectionWriter(str(tmp_path / "out.mcap")) as writer:
            with pytest.raises(ValueError, match=message):
                writer.write(0, args["boxes"], args["scores"], args["labels"], np.eye(4))
    with mcap_io.McapDetectionWriter(str(tmp_path / "out.mcap")) as writer:
        writer.write(0, boxes, scores, np.array([0, -1, 2]), np.eye(4), valid=[True, False, True])


def test_missing_calibration_and_unknown_encoding_name_topic(dataset, tmp_path):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    src = os.path.join(dataset, "mcap", "scene-0001.mcap")
    no_info = str(tmp_path / "no_info.mcap")
    _rewrite(src, no_info, keep=lambda ch, m: ch.topic != "/CAM_BACK/camera_info")
    with pytest.raises(McapFormatError, match="missing calibration of CAM_BACK") as err:
        McapSource(no_info)
    assert no_info in str(err.value) and err.value.topic == "/CAM_BACK/camera_info"

    def to_h264(channel, data):
        if channel.topic != "/CAM_FRONT/image_rect_compressed":
            return data
        msg = CompressedImage.FromString(data)
        msg.format = "h264"
        return msg.SerializeToString()

    video = str(tmp_path / "video.mcap")
    _rewrite(src, video, edit=to_h264)
    with pytest.raises(McapFormatError, match="unknown image format 'h264'") as err:
        McapSource(video)
    assert err.value.topic == "/CAM_FRONT/image_rect_compressed" and err.value.log_time > 0


# ------------------------------------------------------------------ MCAP writer
def test_written_mcap_has_a_data_section_crc_and_messages_in_log_time_order(tmp_path):
    """The Data End record's CRC (was 0) is zlib.crc32 of every byte before it (the
    mcap library's convention: leading magic and header included); /tf (was out of
    order: the ego poses at the camera times) and every other topic go in log-time order."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    path = write_scene(str(tmp_path / "scene.mcap"), 3)
    with open(path, "rb") as f:
        data = f.read()
    offset, opcode, _ = top_level_records(data)[-1]
    assert opcode == OPCODE_DATA_END
    stored = int.from_bytes(data[offset + 9 : offset + 13], "little")
    assert stored != 0 and stored == zlib.crc32(data[:offset])
    with open(path, "rb") as f:
        assert sum(1 for _ in StreamReader(f, validate_crcs=True).records) > 0  # mcap agrees
    with open(path, "rb") as f:
        messages = list(make_reader(f).iter_messages(log_time_order=False))
    tf_times = [m.log_time for _, c, m in messages if c.topic == mcap_io.TF_TOPIC]
    assert len(tf_times) == 7 + 3 * 7 and np.all(np.diff(tf_times) >= 0)
    assert np.all(np.diff([m.log_time for _, _, m in messages]) >= 0)
    # So a damaged byte outside the chunks (a message index) is caught too.
    index = next(o for o, opcode, _ in top_level_records(data) if opcode == 0x07)
    damaged = bytearray(data)
    damaged[index + 9] ^= 0x01
    bad = str(tmp_path / "bad_index_record.mcap")
    with open(bad, "wb") as f:
        f.write(damaged)
    with pytest.raises(McapFormatError, match="data section CRC mismatch"):
        McapSource(bad)


def test_detection_writer_keeps_the_inputs_metadata_and_attachments(tmp_path):
    """predict_mcap copies the input log: its 'bevjax' metadata record (the keyframe
    count the reader checks truncation against) and attachments were dropped."""
    from mcap.reader import make_reader

    source_path = write_scene(str(tmp_path / "in.mcap"), 2, attachment=b"calibration notes")
    out = str(tmp_path / "out.mcap")
    frame = McapSource(source_path)[1]
    with mcap_io.McapDetectionWriter(out, copy_from=source_path) as writer:
        boxes = frame["gt_boxes"][:2].astype(np.float64)
        writer.write(
            int(frame["log_time_ns"]),
            boxes,
            [0.9, 0.8],
            frame["gt_labels"][:2],
            frame["bev2global"],
        )
    with open(out, "rb") as f:
        reader = make_reader(f)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = [(a.name, a.media_type, a.data) for a in reader.iter_attachments()]
    assert metadata["bevjax"]["keyframes"] == "2"
    assert attachments == [("notes.txt", "text/plain", b"calibration notes")]
    copied = McapSource(out)
    assert len(copied) == 2 and copied.sample_tokens == McapSource(source_path).sample_tokens
