"""Small synthetic MCAP logs and a record walker for the reader's bad-input tests
(tests/test_bad_inputs_data.py, tests/test_fuzz.py, tests/test_data_formats.py)."""

import struct

from bevjax.data import mcap_io, synthetic

RECORD_HEADER = struct.Struct("<BQ")  # opcode, content length
OPCODE_CHUNK, OPCODE_DATA_END = 0x06, 0x0F


def write_scene(
    path: str,
    samples: int,
    *,
    scale: float = 0.05,
    chunk_size: int = 8 * 1024,
    edit_jpegs=None,
    attachment: bytes | None = None,
) -> str:
    """A synthetic scene of `samples` keyframes (80x45 images at scale 0.05) written by
    `SceneMcapWriter` in chunks of about `chunk_size` bytes; `edit_jpegs(k, jpegs)` may
    change keyframe k's six JPEGs first, `attachment` is added as 'notes.txt'."""
    config = synthetic.WorldConfig(image_scale=scale, samples_per_scene=samples)
    scene = synthetic.make_scene(3, 0, config)
    renderer = synthetic.Renderer(scene.rig)
    writer = mcap_io.SceneMcapWriter(path, scene, samples, chunk_size=chunk_size)
    for k in range(samples):
        rendered = synthetic.render_sample(scene, k, renderer)
        jpegs = [synthetic.encode_jpeg(image) for image in rendered.images]
        writer.write_sample(k, rendered, edit_jpegs(k, jpegs) if edit_jpegs else jpegs)
    if attachment is not None:
        writer.raw.writer.add_attachment(1, 2, "notes.txt", "text/plain", attachment)
    writer.close()
    return path


def top_level_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, content length) of the data section's records, Data End last."""
    records, offset = [], 8  # after the magic
    while True:
        opcode, length = RECORD_HEADER.unpack_from(data, offset)
        records.append((offset, opcode, length))
        if opcode == OPCODE_DATA_END:
            return records
        offset += RECORD_HEADER.size + length
