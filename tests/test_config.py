import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mocapd.configs import CONFIG_DIR, DEFAULT_CONFIG
from mocapd.daemon.config import Config, key_lines, load_config
from mocapd.daemon.config_doc import render
from mocapd.daemon.errors import ConfigError


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(textwrap.dedent(text))
    return p


def test_default_config_is_valid_and_complete():
    cfg = load_config(DEFAULT_CONFIG)
    assert cfg.cameras[0].kind == "v4l2"
    # the shipped file is exactly the schema's rendering: every key, current defaults
    assert DEFAULT_CONFIG.read_text() == render()
    # and its values equal the models' defaults
    d = Config()
    for sec in ("daemon", "rig", "model", "fitting", "filter", "recording", "refine", "metrics", "preview"):
        assert getattr(cfg, sec) == getattr(d, sec), sec


#: examples that name the user's own data: valid but for that file (which check-config reports)
USER_FILES = {"replay.toml": "cameras[0].path", "webcams.toml": "rig.calibration"}


@pytest.mark.parametrize("example", sorted((CONFIG_DIR / "examples").glob("*.toml")), ids=lambda p: p.name)
def test_examples_validate(example):
    if example.name not in USER_FILES:
        load_config(example, check_files=True)  # as `mocapd run` loads it
        return
    with pytest.raises(ConfigError) as e:
        load_config(example, check_files=True)
    ((_f, _line, key, msg),) = e.value.problems
    assert key == USER_FILES[example.name] and "not found" in msg


def test_misspelled_key_names_key_and_line(tmp_path):
    p = write(tmp_path, """\
        [model]
        path = "blazepose_full"

        [[cameras]]
        name = "a"
        kind = "v4l2"

        [[cameras]]
        name = "b"
        kind = "v4l2"
        fsp = 30
        """)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    (file, line, key, msg), = ei.value.problems
    assert file == str(p) and line == 11 and key == "cameras[1].fsp" and "unknown key" in msg


@pytest.mark.parametrize("text,key,msg", [
    ('[[cameras]]\nname = "a"\nkind = "v4l2"\nfsp = 30\n', "cameras[0].fsp", "unknown key (did you mean fps?)"),
    ('[daemon]\nstatus_intervall_s = 3\n', "daemon.status_intervall_s",
     "unknown key (did you mean status_interval_s?)"),
    ('[camera]\nname = "a"\n', "camera", "unknown key (did you mean cameras?)"),
    ('[[outputs]]\nkind = "maestro"\nport = "loop://"\n[[outputs.channels]]\nname = "e"\nindex = 0\n'
     'joint = "l_elbow"\nangle = "euler_y"\nmaxspeed = 3\n', "outputs[0].channels[0].maxspeed",
     "unknown key (did you mean max_speed?)"),
    ('[filter]\nwobble = 1\n', "filter.wobble", "unknown key (typo?)"),
])
def test_an_unknown_key_names_the_nearest_key(tmp_path, text, key, msg):
    """A typo'd key said "unknown key (typo?)": the key it was meant as is named when one is
    near (a user reads which spelling the file wants without opening config/default.toml)."""
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert (key, msg) in [(k, m) for _f, _line, k, m in ei.value.problems], ei.value.problems


def test_every_problem_is_reported(tmp_path):
    p = write(tmp_path, """\
        [fitting]
        iters = -1
        solver = "newton"
        [metrics]
        port = 99999
        """)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    got = {(k, line) for _, line, k, _ in ei.value.problems}
    assert got == {("fitting.iters", 2), ("fitting.solver", 3), ("metrics.port", 5)}


def test_cross_checks(tmp_path):
    p = write(tmp_path, """\
        [[cameras]]
        name = "a"
        kind = "video"
        [[cameras]]
        name = "a"
        kind = "v4l2"
        """)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    msgs = " ".join(m for *_, m in ei.value.problems)
    assert "needs a path" in msgs and "duplicate camera name" in msgs


def test_bad_toml_and_missing_file(tmp_path):
    p = write(tmp_path, "[model\npath = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_relative_paths_resolve_against_file(tmp_path):
    from mocapd.calibration.camera import CameraModel
    from mocapd.calibration.formats import save_calibration

    save_calibration([CameraModel.from_fov("cam0", (640, 480), 60.0)], tmp_path / "calib.toml")
    p = write(tmp_path, '[rig]\ncalibration = "calib.toml"\n')
    cfg = load_config(p)
    assert cfg.resolve_path(cfg.rig.calibration) == tmp_path / "calib.toml"


def test_body_model_path_resolves_and_must_exist(tmp_path, monkeypatch):
    """fitting.body: relative to the config's folder (not the working directory), and a
    missing file is refused at load, naming the key and its line."""
    (tmp_path / "me.npz").write_bytes(b"PK\x03\x04")
    monkeypatch.chdir("/")
    cfg = load_config(write(tmp_path, '[fitting]\nbody = "me.npz"\n'))
    assert cfg.fitting.body == str(tmp_path / "me.npz")
    assert load_config(write(tmp_path, "[fitting]\niters = 3\n")).fitting.body == "open"
    with pytest.raises(ConfigError) as e:
        load_config(write(tmp_path, '# my rig\n[fitting]\nbody = "SMPL_NEUTRAL.npz"\n'))
    ((_f, line, key, msg),) = e.value.problems
    assert (line, key) == (3, "fitting.body") and str(tmp_path / "SMPL_NEUTRAL.npz") in msg


def test_a_body_file_that_is_no_body_model_is_refused_where_files_are_checked(tmp_path):
    """check-config (and run, its reload) said "ok" for a fitting.body that exists but is no
    usable body model (a truncated npz, a MANO hand), which the pipeline's start then refused
    (a reload had torn the running pipeline down first): the file is loaded as run loads it,
    its problem named under fitting.body."""
    import numpy as np

    from mocapd.fitting.body_model import save_body_model
    from mocapd.fitting.toy_body import make_toy_body

    save_body_model(make_toy_body(), tmp_path / "toy.npz")
    (tmp_path / "cut.npz").write_bytes((tmp_path / "toy.npz").read_bytes()[:5000])
    a = make_toy_body().to_arrays()
    np.savez(tmp_path / "tree.npz", **dict(a, parents=np.r_[a["parents"][:16], 12, a["parents"][17:]]))
    ok = load_config(write(tmp_path, '[fitting]\nbody = "toy.npz"\n'), check_files=True, own_cameras=False)
    assert ok.fitting.body == str(tmp_path / "toy.npz")
    for name, what in (("cut.npz", "not a readable npz"), ("tree.npz", "parents are not SMPL's joint tree")):
        text = f'[fitting]\nbody = "{name}"\n'
        load_config(write(tmp_path, text), own_cameras=False)  # (not loaded where files are not checked)
        with pytest.raises(ConfigError) as e:
            load_config(write(tmp_path, text), check_files=True, own_cameras=False)
        ((_f, line, key, msg),) = e.value.problems
        assert (line, key) == (2, "fitting.body") and name in msg and what in msg, msg


def test_model_path_resolves_and_must_have_a_spec(tmp_path, monkeypatch):
    """model.path: a shipped name stays a name; a path is relative to the config's folder;
    no spec found, or a spec whose network file is missing, is refused at load, naming
    model.path and its line."""
    from mocapd.fitting.onnx_runtime import resolve_model_path

    shipped = resolve_model_path("blazepose_full")
    spec = shipped.read_text().replace(f'"{shipped.with_suffix(".onnx").name}"', '"mine.onnx"')
    assert '"mine.onnx"' in spec
    (tmp_path / "mine.toml").write_text(spec)
    (tmp_path / "mine.onnx").write_bytes(b"")  # (only its presence is checked at load)
    (tmp_path / "blazepose_detector.onnx").write_bytes(b"")  # (the person detector the spec names: the same)
    (tmp_path / "lost.toml").write_text(spec.replace('"mine.onnx"', '"lost.onnx"'))
    monkeypatch.chdir("/")
    assert load_config(write(tmp_path, '[model]\npath = "blazepose_full"\n')).model.path == "blazepose_full"
    assert load_config(write(tmp_path, '[model]\npath = "mine.onnx"\n')).model.path == str(tmp_path / "mine.onnx")
    for bad in ("other.onnx", "no_such_shipped_model"):
        with pytest.raises(ConfigError) as e:
            load_config(write(tmp_path, f'[model]\npath = "{bad}"\n'))
        ((_f, line, key, msg),) = e.value.problems
        assert (line, key) == (2, "model.path") and "no spec found" in msg
    with pytest.raises(ConfigError) as e:
        load_config(write(tmp_path, '[model]\npath = "lost.toml"\n'))
    ((_f, line, key, msg),) = e.value.problems
    assert (line, key) == (2, "model.path") and "lost.onnx" in msg and "does not exist" in msg


def test_shipped_default_paths_resolve_against_the_working_directory(tmp_path, monkeypatch):
    """No --config: recordings and the refine queue go where mocapd runs, not into the
    installed package's config folder; a copy of the same file resolves against its own."""
    monkeypatch.chdir(tmp_path)
    cfg = load_config(None)
    assert cfg.resolve_path(cfg.recording.dir) == tmp_path / "recordings"
    assert cfg.resolve_path(cfg.refine.queue_dir) == tmp_path / "refine-queue"
    copy = tmp_path / "etc" / "mocapd.toml"
    copy.parent.mkdir()
    copy.write_text(DEFAULT_CONFIG.read_text())
    c2 = load_config(copy)
    assert c2.resolve_path(c2.recording.dir) == tmp_path / "etc" / "recordings"


def test_key_lines_dotted_and_nested():
    lines = key_lines('a = 1\n[t]\nx.y = 2\n[[arr]]\nk = 1\n[[arr]]\nk = 2\n[[arr.sub]]\nz = 0\n')
    assert lines[("a",)] == 1 and lines[("t", "x", "y")] == 3
    assert lines[("arr", 1, "k")] == 7 and lines[("arr", 1, "sub", 0, "z")] == 9


def test_key_lines_count_a_nested_array_per_parent_element(tmp_path):
    """The second output's first channel was looked up as channels[2] (one count over the
    file) and its error fell back to the [[outputs]] header's line (audit)."""
    text = ('[[outputs]]\nkind = "maestro"\n[[outputs.channels]]\nname = "a"\n[[outputs.channels]]\n'
            'name = "b"\n[[outputs]]\nkind = "ssc32"\n[[outputs.channels]]\nmax = 9000\n')
    lines = key_lines(text)
    assert lines[("outputs", 0, "channels", 1, "name")] == 6
    assert lines[("outputs", 1, "channels", 0)] == 9 and lines[("outputs", 1, "channels", 0, "max")] == 10
    assert ("outputs", 0, "channels", 2) not in lines


def test_a_misspelled_array_of_tables_names_its_line(tmp_path):
    """`[[camera]]` for `[[cameras]]` was reported without a line ("c.toml: camera: unknown
    key"): the array is found at its first header; `[cameras]` (a table, not an array of
    tables) says to write [[cameras]]."""
    assert key_lines('a = 1\n[[arr]]\nk = 1\n[[arr]]\nk = 2\n')[("arr",)] == 2
    p = write(tmp_path, 'x = 1\n[[camera]]\nname = "a"\nkind = "v4l2"\n[[camera]]\nname = "b"\n')
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert (2, "camera", "unknown key (did you mean cameras?)") in [(n, k, m) for _f, n, k, m in ei.value.problems]
    p = write(tmp_path, '[cameras]\nname = "a"\nkind = "v4l2"\n[outputs]\nkind = "vmc"\n')
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    got = [(n, k, m) for _f, n, k, m in ei.value.problems]
    assert (1, "cameras", "a list of tables: write each entry as [[cameras]], not [cameras]") in got, got
    assert (4, "outputs", "a list of tables: write each entry as [[outputs]], not [outputs]") in got, got


def test_a_value_of_neither_type_of_a_union_is_one_problem(tmp_path):
    """`device = [0]` was two problems under keys no file has: cameras[0].device.str "should be
    a valid string" and cameras[0].device.int "should be a valid integer"."""
    p = write(tmp_path, '[[cameras]]\nname = "a"\nkind = "v4l2"\ndevice = [0]\n')
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert [(n, k, m) for _f, n, k, m in ei.value.problems] == [
        (4, "cameras[0].device", "Input should be a string or an integer (got [0])")]


def test_an_output_key_after_its_channels_says_where_it_belongs(tmp_path):
    """TOML puts every key after a [[outputs.channels]] header into that channel: an output's
    own key appended at the end of its block (estop_input, rate_hz) was "unknown key (typo?)"."""
    p = write(tmp_path, '[[cameras]]\nname = "a"\nkind = "fake"\n[[outputs]]\nkind = "maestro"\nport = "loop://"\n'
                        '[[outputs.channels]]\nname = "e"\nindex = 0\njoint = "l_elbow"\nangle = "euler_y"\n'
                        'unit = "us"\noffset = 1500.0\nneutral = 1500.0\nmin = 1000.0\nmax = 2000.0\n'
                        'max_speed = 1500.0\nestop_input = "/run/mocapd/ESTOP"\n')
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert [(n, k, m) for _f, n, k, m in ei.value.problems] == [
        (18, "outputs[0].channels[0].estop_input", "unknown key: estop_input is a key of outputs[0], not of its "
         "channels: write it above its first [[outputs.channels]] (every key after a table's header is that "
         "table's)")]


def test_check_config_cli(tmp_path):
    good = subprocess.run([sys.executable, "-m", "mocapd.daemon.cli", "check-config", str(DEFAULT_CONFIG)],
                          capture_output=True, text=True)
    assert good.returncode == 0 and good.stdout.strip().endswith("ok")
    p = write(tmp_path, "[filter]\nmin_cutof_hz = 2\n")
    bad = subprocess.run([sys.executable, "-m", "mocapd.daemon.cli", "check-config", str(p)],
                         capture_output=True, text=True)
    assert bad.returncode == 1
    assert f"{p}:2: filter.min_cutof_hz: unknown key" in bad.stderr
