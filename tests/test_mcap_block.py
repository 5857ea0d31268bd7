"""The block MCAP writer (wmr_rt.flightlog.writer.mcap_block, D73) writes the file mcap's own writer writes.

The same schemas, channels, metadata and messages go to ``mcap.writer.Writer`` one message per call and to
:class:`BlockWriter` a block at a time; the two files must be equal byte for byte (chunk boundaries, message
indexes, statistics, summary, CRCs), and the mcap package's reader must read every message back, CRCs checked.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from wmr_rt.flightlog.writer.mcap_block import BlockWriter

LIBRARY = "wmr-rt test"


Call = tuple[str, Any]


def _script(seed: int, blocks: int) -> list[Call]:
    """A writer's calls: fixed-size blocks on one channel or interleaved over two, single messages of any size,
    metadata and flushes, with times that go back and forth (as the recorder's blocks of different rings do)."""
    rng = np.random.default_rng(seed)
    calls: list[Call] = []
    t = 1_000_000_000
    for _ in range(blocks):
        what = rng.integers(0, 10)
        k = int(rng.integers(1, 5000))
        if what < 4:  # one channel: telemetry-like, 300-ish bytes
            size = 296
            times = t + np.sort(rng.integers(0, 10**9, k)).astype(np.int64)
            calls.append(("block", (3, times, rng.integers(0, 256, k * size, dtype=np.uint8).tobytes())))
        elif what < 7:  # two channels interleaved: CAN frames, 40 bytes
            size = 40
            times = t + np.sort(rng.integers(0, 10**9, k)).astype(np.int64)
            ids = rng.choice(np.array([1, 2], dtype=np.uint16), k)
            calls.append(("block", (ids, times, rng.integers(0, 256, k * size, dtype=np.uint8).tobytes())))
        elif what < 8:
            n = int(rng.integers(0, 200))
            calls.append(("one", (4, int(t + rng.integers(-(10**8), 10**9)), rng.bytes(n))))
        elif what < 9:
            calls.append(("meta", (f"m{len(calls)}", {"k": str(k)})))
        else:
            calls.append(("flush", None))
        t += int(rng.integers(0, 2 * 10**9))
    return calls


def _setup(w: Writer | BlockWriter) -> None:
    w.start(profile="ros2", library=LIBRARY)
    for name in ("a/msg/A", "b/msg/B"):
        sid = w.register_schema(name, "ros2msg", f"# {name}\nfloat64 x\n".encode())
    for topic in ("/can/rx", "/can/tx", "/tel", "/events"):
        w.register_channel(topic, "cdr", sid)
    w.add_metadata("run", {"config": "x = 1"})


def _with_mcap(calls: list[Call]) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD, enable_data_crcs=True)
    _setup(w)
    for kind, args in calls:
        if kind == "block":
            ids, times, data = args
            size = len(data) // len(times)
            for i, ns in enumerate(times.tolist()):
                ch = int(ids) if np.ndim(ids) == 0 else int(ids[i])
                w.add_message(ch, log_time=ns, publish_time=ns, data=data[i * size : (i + 1) * size], sequence=0)
        elif kind == "one":
            ch, ns, data = args
            w.add_message(ch, log_time=ns, publish_time=ns, data=data, sequence=0)
        elif kind == "meta":
            w.add_metadata(*args)
        else:
            w.flush()  # type: ignore[no-untyped-call]
    w.finish()  # type: ignore[no-untyped-call]
    return buf.getvalue()


def _with_blocks(calls: list[Call]) -> bytes:
    buf = io.BytesIO()
    w = BlockWriter(buf)
    _setup(w)
    for kind, args in calls:
        if kind == "block":
            w.add_messages(*args)
        elif kind == "one":
            ch, ns, data = args
            w.add_message(ch, log_time=ns, publish_time=ns, data=data)
        elif kind == "meta":
            w.add_metadata(*args)
        else:
            w.flush()
    w.finish()
    return buf.getvalue()


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_file_is_the_mcap_writers_byte_for_byte(seed: int) -> None:
    calls = _script(seed, 40)
    expected = _with_mcap(calls)
    got = _with_blocks(calls)
    assert len(got) == len(expected)
    assert got == expected
    # And it is a file: the mcap package reads every message back, in order, the CRCs checked.
    reader = make_reader(io.BytesIO(got), validate_crcs=True)
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    n = sum(len(a[1]) if k == "block" else 1 for k, a in calls if k in ("block", "one"))
    assert summary.statistics.message_count == n
    assert len(summary.chunk_indexes) > 2  # the blocks were cut into several chunks
    assert sum(1 for _ in reader.iter_messages(log_time_order=False)) == n


def test_a_block_larger_than_a_chunk_is_cut_where_the_one_at_a_time_writer_cuts() -> None:
    times = np.arange(20_000, dtype=np.int64) * 1000
    data = np.arange(20_000 * 200, dtype=np.uint32).astype(np.uint8).tobytes()  # 200-byte payloads: ~4.6 MB
    calls: list[Call] = [("block", (3, times, data))]
    got = _with_blocks(calls)
    assert got == _with_mcap(calls)
    summary = make_reader(io.BytesIO(got)).get_summary()
    assert summary is not None
    assert len(summary.chunk_indexes) == 5  # 1 MiB chunks of 231-byte records


def test_bad_payload_length_is_refused() -> None:
    w = BlockWriter(io.BytesIO())
    w.start("ros2", LIBRARY)
    with pytest.raises(ValueError, match="do not divide"):
        w.add_messages(1, np.arange(3), b"\0" * 10)


def test_a_write_error_raises_from_the_call_that_wrote(tmp_path: object) -> None:
    class Full(io.RawIOBase):
        def writable(self) -> bool:
            return True

        def write(self, b: object) -> int:
            raise OSError(28, "No space left on device")

    w = BlockWriter(Full())  # type: ignore[arg-type]
    with pytest.raises(OSError, match="No space"):
        w.start("ros2", LIBRARY)
