"""What a command may write (docs/outputs.md): an output over or inside an input is refused,
``--force`` or not; nothing inside a training run; no existing file replaced without
``--force``; a refused run leaves nothing behind. Each case is one line, exit 2, before any
model loads, and the files are left as they were."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from geomprompt.cli import main
from helpers import write_tiny_checkpoints
from test_recordings_fixtures import rgbd_streams, write_recording


def _bag_folder(folder: Path) -> Path:
    """A ROS 2 bag folder (metadata.yaml + MCAP) of three colour frames."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    t = ts.types
    folder.parent.mkdir(parents=True)
    with Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/c/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        for stamp, fields, *_ in rgbd_streams(3)["/cam/color/image_raw"]:
            sec, nsec = divmod(stamp, 1_000_000_000)
            hdr = t["std_msgs/msg/Header"](
                stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="cam"
            )
            msg = t["sensor_msgs/msg/Image"](header=hdr, **fields)
            writer.write(conn, stamp, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
    return folder


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("outputs")
    ckpt = write_tiny_checkpoints(root / "ckpt")
    mcap = write_recording(root / "in.mcap", rgbd_streams(3))
    bag_dir = _bag_folder(root / "parent" / "bag")
    run = root / "run"  # a training run folder
    (run / "best").mkdir(parents=True)
    (run / "config.yaml").write_text("method: geomprompt\n")
    return {"root": root, "ckpt": ckpt, "mcap": mcap, "bag_dir": bag_dir, "run": run}


def _flags(ckpt: Path) -> list[str]:
    return ["--segmenter", "dformer_tiny", "--segmenter-checkpoint", str(ckpt / "seg"),
            "--prompt-checkpoint", str(ckpt / "prompt"), "--device", "cpu"]  # fmt: skip


def _digest(path: Path) -> str:
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _refused(capsys, argv: list[str], fragment: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if not ln.startswith("(set GEOMPROMPT_DEBUG")]
    assert "Traceback" not in err and len(lines) == 1, err
    assert fragment in lines[0], err
    return lines[0]


def test_predict_never_writes_over_its_input_recording(world, capsys):
    mcap, bag_dir = world["mcap"], world["bag_dir"]
    before = {p: _digest(p) for p in (mcap, bag_dir)}
    flags = _flags(world["ckpt"])
    _refused(capsys, ["predict", str(mcap), *flags, "--out", str(mcap), "--force"],
             f"--out {mcap} is the input INPUT {mcap}")  # fmt: skip
    # the folder --out PARENT would hold PARENT/bag: the input bag folder itself
    _refused(capsys, ["predict", str(bag_dir), *flags, "--out", str(bag_dir.parent), "--force"],
             f"output {bag_dir} is the input INPUT {bag_dir}")  # fmt: skip
    _refused(capsys, ["predict", str(bag_dir), *flags, "--out", str(bag_dir / "x"), "--force"],
             "lies inside the input INPUT")  # fmt: skip
    link = world["root"] / "link.mcap"  # the same file under another name
    link.symlink_to(mcap)
    _refused(capsys, ["predict", str(mcap), *flags, "--out", str(link), "--force"],
             f"--out {link} is the input INPUT {mcap}")  # fmt: skip
    assert {p: _digest(p) for p in (mcap, bag_dir)} == before


def test_eval_never_writes_into_a_training_run(world, capsys):
    run = world["run"]
    before = _digest(run)
    argv = ["eval", "--data", str(world["root"] / "data"), "--segmenter", "dformer_tiny",
            "--segmenter-checkpoint", str(world["ckpt"] / "seg"), "--depth-source", "gt",
            "--out", str(run / "config.yaml"), "--force"]  # fmt: skip
    _refused(capsys, argv, f"is inside the training run {run}")
    assert _digest(run) == before


#: Per command: its arguments before ``--out`` (``{r}``: the world's root, ``{c}``: the
#: checkpoints) and the file of an earlier run (or the user's own) in ``--out``.
_ROUTED = ("--data {r}/data --segmenter dformer_tiny --segmenter-checkpoint {c}/seg "
           "--prompt-checkpoint {c}/prompt --recovery-checkpoint {c}/rec")  # fmt: skip
_EXISTING = [
    ("report", "report {r}/results", "tables.md"),
    ("report-config", "report {r}/results", "config.yaml"),
    ("fit-router", "fit-router " + _ROUTED, "router.json"),
    ("stream-eval", "stream-eval " + _ROUTED + " --router {c}", "stream.json"),
    ("alternatives", "alternatives " + _ROUTED, "alternatives.md"),
    ("sweep", "sweep " + _ROUTED.replace(" --prompt-checkpoint {c}/prompt", "") + " --no-resume",
     "sweep.csv"),
    ("predict", "predict {r}/in.mcap --route auto " + _ROUTED[len("--data {r}/data ") :],
     "predictions.json"),
]  # fmt: skip


@pytest.mark.parametrize("argv, name", [c[1:] for c in _EXISTING], ids=[c[0] for c in _EXISTING])
def test_existing_files_are_replaced_only_with_force(world, tmp_path, capsys, argv, name):
    out = tmp_path / "out"
    out.mkdir()
    mine = out / name
    mine.write_text("my own\n")
    words = argv.format(r=world["root"], c=world["ckpt"]).split()
    _refused(capsys, [*words, "--out", str(out)], f"{mine} exists and would be replaced")
    assert mine.read_text() == "my own\n"


def test_bench_refuses_an_earlier_report_and_its_table(world, tmp_path, capsys, monkeypatch):
    import geomprompt.benchmark.bench as bench

    def measured(*args, **kwargs):
        raise AssertionError("the bench ran: its outputs were not checked first")

    monkeypatch.setattr(bench, "run_bench", measured)
    out = tmp_path / "bench.json"
    out.with_suffix(".md").write_text("| my table |\n")
    _refused(capsys, ["bench", "--out", str(out)], f"{out.with_suffix('.md')} exists")


def test_demo_and_reproduce_continue_only_their_own_folder(tmp_path, capsys, monkeypatch):
    import geomprompt.demo as demo
    import geomprompt.reproduce.runner as runner
    from geomprompt.config import dump_header
    from geomprompt.demo.cli import DemoConfig
    from geomprompt.outputs import check_outputs

    def ran(*args, **kwargs):
        raise AssertionError("the work started: the folder was not checked first")

    monkeypatch.setattr(demo, "run_demo", ran)
    monkeypatch.setattr(runner, "run_plan", ran)

    out = tmp_path / "demo"
    out.mkdir()
    (out / "tables.md").write_text("mine\n")
    _refused(capsys, ["demo", "--out", str(out)], "holds files no earlier `geomprompt demo` wrote")
    check_outputs(DemoConfig(out=str(out), force=True), "demo")  # --force: written into
    (out / "config.yaml").write_text(dump_header("demo") + "quick: true\n")
    check_outputs(DemoConfig(out=str(out)), "demo")  # an earlier demo's folder: continued
    plan = tmp_path / "paper"
    plan.mkdir()
    (plan / "notes.txt").write_text("mine\n")
    argv = ["reproduce", "--data", str(tmp_path / "data"), "--out", str(plan)]
    _refused(capsys, argv, "holds files no earlier `geomprompt reproduce` wrote (notes.txt)")


def test_a_missing_rerun_folder_is_said_before_work_and_leaves_nothing(world, tmp_path, capsys):
    out = tmp_path / "o.mcap"
    rrd = tmp_path / "missing" / "o.rrd"
    argv = ["predict", str(world["mcap"]), *_flags(world["ckpt"]), "--route", "auto",
            "--out", str(out), "--rerun", str(rrd)]  # fmt: skip
    _refused(capsys, argv, f"--rerun {rrd}: the folder {rrd.parent} does not exist")
    assert not out.exists() and not rrd.parent.exists()


def test_a_failed_rerun_writer_removes_the_recording_it_began(world, tmp_path, monkeypatch):
    """A Rerun file that cannot be opened once the models are loaded: the output recording
    begun for it is removed, so the rerun is not refused as existing."""
    import geomprompt.recordings as recordings

    class Broken:
        def __init__(self, *args, **kwargs):
            raise OSError("disk full")

    monkeypatch.setattr(recordings, "RerunWriter", Broken)
    out = tmp_path / "o.mcap"
    argv = ["predict", str(world["mcap"]), *_flags(world["ckpt"]), "--route", "auto",
            "--out", str(out), "--rerun", str(tmp_path / "o.rrd")]  # fmt: skip
    with pytest.raises(OSError, match="disk full"):
        main(argv)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ checked before the work
@pytest.mark.parametrize(
    "argv, fragment",
    [
        ("--sequences 1000000000", "60000000000 images need about"),
        ("--sequences 2 --frames 1000000000", "2000000000 images need about"),
        ("--train 1000000000 --size 480x640", "GiB of disk, but"),
    ],
    ids=["sequences", "frames", "images"],
)
def test_synth_sizes_that_cannot_fit_the_disk_are_refused(
    tmp_path, capsys, monkeypatch, argv, fragment
):
    import geomprompt.data.synth as synth
    import geomprompt.data.synth.sequences as sequences

    def generated(*args, **kwargs):
        raise AssertionError("the images were generated: their size was not checked first")

    monkeypatch.setattr(synth, "generate_dataset", generated)
    monkeypatch.setattr(sequences, "generate_sequences", generated)
    out = tmp_path / "s"
    _refused(capsys, ["synth", *argv.split(), "--out", str(out)], fragment)
    assert not out.exists()


def test_synth_sequence_records_that_cannot_fit_memory_are_refused(tmp_path, capsys, monkeypatch):
    import geomprompt.data.cli as synth_cli
    import geomprompt.data.synth.sequences as sequences

    def generated(*args, **kwargs):
        raise AssertionError("the sequences were generated: their size was not checked first")

    monkeypatch.setattr(sequences, "generate_sequences", generated)
    monkeypatch.setattr(synth_cli, "_available_memory", lambda: 10 * 2**20)  # 10 MiB
    out = tmp_path / "s"
    argv = ["synth", "--sequences", "100", "--frames", "100", "--out", str(out)]
    _refused(capsys, argv, "the records of the 10000 frames (sequences.json) need about")
    assert not out.exists()


def test_app_address_is_checked_before_anything_loads(tmp_path, capsys):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        app = ["app", "--demo", str(tmp_path)]
        _refused(capsys, [*app, "--port", str(port)], f"--port {port} on 127.0.0.1 is in use")
    _refused(capsys, [*app, "--host", "no-such-host.invalid"],
             "--host no-such-host.invalid: no such host name or address")  # fmt: skip
    _refused(capsys, [*app, "--host", "192.0.2.1"],  # TEST-NET-1: never this machine's
             "--host 192.0.2.1 is not an address of this machine")  # fmt: skip


def test_an_empty_image_in_a_recording_names_its_topic_and_stamp(world, tmp_path, capsys):
    import numpy as np

    from geomprompt.recordings import RecordingOptions, RecordingReader
    from test_recordings_fixtures import T0

    streams = rgbd_streams(3)
    colour = "/cam/color/image_raw"
    empty = {"height": 0, "width": 0, "encoding": "bgr8", "is_bigendian": 0, "step": 0,
             "data": np.zeros(0, np.uint8)}  # fmt: skip
    first = dict(streams, **{colour: [(T0, empty), *streams[colour][1:]]})
    bag = write_recording(tmp_path / "first.bag", first)
    out = tmp_path / "o"
    _refused(capsys, ["predict", str(bag), *_flags(world["ckpt"]), "--out", str(out)],
             f"colour topic {colour}: the message stamped {T0} ns is a 0x0 image")  # fmt: skip
    assert not out.exists()
    stamp = streams[colour][2][0]
    later = dict(streams, **{colour: [*streams[colour][:2], (stamp, empty)]})
    reader = RecordingReader(write_recording(tmp_path / "later.mcap", later), RecordingOptions())
    with pytest.raises(ValueError, match=f"the message stamped {stamp} ns is a 0x0 image"):
        list(reader)


def test_pipeline_says_what_it_does_with_a_large_image(world, monkeypatch):
    import numpy as np

    import geomprompt.constants as constants
    from geomprompt.checks import begin_command
    from geomprompt.predict import Pipeline

    pipe = Pipeline.from_checkpoints(segmenter="dformer_tiny", device="cpu",
                                     segmenter_checkpoint=str(world["ckpt"] / "seg"),
                                     prompt_checkpoint=str(world["ckpt"] / "prompt"))  # fmt: skip
    with pytest.raises(ValueError, match="is over 4096 pixels on a side .* downscale it first"):
        pipe(np.zeros((4097, 32, 3), np.uint8))
    monkeypatch.setattr(constants, "LARGE_PIXELS", 48 * 48)
    begin_command(None)
    with pytest.warns(UserWarning, match=r"image 64x64 \(HxW\) is segmented at full size: about"):
        result = pipe(np.zeros((64, 64, 3), np.uint8))
    assert result.labels.shape == (64, 64)


# ------------------------------------------------------------------ a run killed mid-recording
_KILL_AFTER = 2
#: Runs ``geomprompt predict`` in a child process that SIGKILLs itself once its second frame
#: is written and flushed: no handler, no ``finally`` runs, as with ``kill -9``.
_KILLED_PREDICT = f"""
import os, signal, sys
from geomprompt.recordings import writer
write = writer.RecordingWriter.write
def killing(self, *args):
    write(self, *args)
    if self.frames == {_KILL_AFTER}:
        os.kill(os.getpid(), signal.SIGKILL)
writer.RecordingWriter.write = killing
from geomprompt.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _messages(path: Path) -> dict[str, list[bytes]]:
    """The messages of a finished MCAP by topic, read by the mcap package's own reader."""
    from mcap.reader import make_reader

    found: dict[str, list[bytes]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # finished: summary and index
        for _, channel, message in reader.iter_messages(log_time_order=False):
            found.setdefault(channel.topic, []).append(bytes(message.data))
    return found


def _routes(messages: dict[str, list[bytes]]) -> list[dict]:
    """The route records, without their latencies (which differ from run to run)."""
    import json

    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    found = []
    for data in messages["/geomprompt/route"]:
        record = json.loads(ts.deserialize_cdr(data, "std_msgs/msg/String").data)
        found.append({k: v for k, v in record.items() if k != "latency_ms"})
    return found


def test_a_killed_recording_run_is_recovered_and_resumed(world, tmp_path, capsys):
    import subprocess
    import sys

    rec = write_recording(tmp_path / "rec.mcap", rgbd_streams(4))
    flags = [*_flags(world["ckpt"]), "--trust-depth"]
    full = tmp_path / "full.mcap"
    assert main(["predict", str(rec), *flags, "--out", str(full)]) == 0
    expected = _messages(full)
    capsys.readouterr()
    out = tmp_path / "killed.mcap"
    argv = ["predict", str(rec), *flags, "--out", str(out)]
    child = subprocess.run([sys.executable, "-c", _KILLED_PREDICT, *argv], capture_output=True)
    assert child.returncode == -9, child.stderr.decode()
    labels = "/geomprompt/labels"

    _refused(capsys, argv, f"{out} exists and would be replaced: pass --force")
    assert main(["recover", str(out)]) == 0
    recovered = _messages(tmp_path / "killed.recovered.mcap")
    assert recovered[labels] == expected[labels][:_KILL_AFTER]
    assert recovered["/geomprompt/classes"] == expected["/geomprompt/classes"]

    assert main([*argv, "--resume"]) == 0
    resumed = _messages(out)
    for topic in ("/geomprompt/classes", labels, "/geomprompt/overlay"):
        assert resumed[topic] == expected[topic]  # every frame once: the killed run's, the rest
    assert _routes(resumed) == _routes(expected)
    assert not list(tmp_path.glob(".killed*"))
    capsys.readouterr()
    _refused(capsys, [*argv, "--resume"], f"--resume: {out} is finished")


def test_a_failed_predict_removes_the_outputs_it_began(world, tmp_path, capsys):
    """An image is written, then a video turns out unreadable: the image's files go again,
    so the rerun (with the video fixed) is not refused as existing."""
    import numpy as np
    from PIL import Image

    image, video = tmp_path / "a.png", tmp_path / "clip.mp4"
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(image)
    video.write_bytes(b"not a video")
    out = tmp_path / "o"
    argv = ["predict", str(image), str(video), *_flags(world["ckpt"]), "--out", str(out)]
    assert main(argv) == 2
    assert "cannot read video" in capsys.readouterr().err
    assert not out.exists() or list(out.iterdir()) == []
    assert main(["predict", str(image), *_flags(world["ckpt"]), "--out", str(out)]) == 0
