"""Render passes and comparison panels as tasks on a Dask cluster (sphere_patch.tools.tasks,
sphere_patch.tools.cluster): the merged image is the single-process render bit for bit, on a local
cluster, through a scheduler address and after a worker is killed mid-render; an interrupted
run resumes from its saved passes without rendering them again; bad options are refused.

Every process renders with one Dr.Jit thread here: with more, Mitsuba's film adds the
samples in an order that varies from run to run (sphere_patch.tools.tasks), so no two renders,
in one process or not, need agree in the last bit."""

import os
import signal
import sys
import threading

import cloudpickle
import numpy as np
import pytest

import sphere_patch as sp
from sphere_patch.tools import cluster, render
from sphere_patch.tools.render import PassSum, render_file
from sphere_patch.tools.tasks import open_runner

from conftest import ROOT

from distributed import get_task_stream
from distributed.diagnostics.plugin import WorkerPlugin


SCENE = os.path.join(ROOT, "scenes", "icosphere.xml")
RES = (48, 32)
SPP, PASSES = 16, 4

# The worker plugin below travels to the workers by value: they cannot import this module.
cloudpickle.register_pickle_by_value(sys.modules[__name__])


def render_here(out, **kw):
    """The single-process render (one Dr.Jit thread), without a progress bar."""
    with open_runner(threads=1) as runner:
        return render_file(SCENE, str(out), SPP, RES, passes=PASSES, progress=False,
                           runner=runner, **kw)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return render_here(tmp_path_factory.mktemp("ref") / "ref.exr")


@pytest.fixture(scope="module")
def runner():
    """A local cluster of 2 workers of one Dr.Jit thread each, started from a process whose
    environment does not name the libLLVM: the workers must find it themselves."""
    saved = os.environ.pop("DRJIT_LIBLLVM_PATH")
    try:
        with cluster.local(2, threads=1) as r:
            os.environ["DRJIT_LIBLLVM_PATH"] = saved
            yield r
    finally:
        os.environ["DRJIT_LIBLLVM_PATH"] = saved


def test_workers_find_the_libllvm_and_use_one_thread(runner):
    found = runner.client.run(lambda: os.environ.get("DRJIT_LIBLLVM_PATH"))
    assert len(found) == 2 and set(found.values()) == {sp.LLVM_PATH}
    threads = runner.client.run(lambda: __import__("drjit").thread_count())
    assert set(threads.values()) == {1}


def test_two_workers_give_the_single_process_image_bit_for_bit(runner, reference, tmp_path):
    with get_task_stream(runner.client) as stream:
        image = render_file(SCENE, str(tmp_path / "a.exr"), SPP, RES, passes=PASSES,
                            progress=False, runner=runner)
    assert image.dtype == np.float32 and np.array_equal(image, reference)
    workers = {t["worker"] for t in stream.data if str(t["key"]).startswith("pass_task")}
    assert len(workers) == 2                      # both workers rendered passes
    assert not os.path.exists(tmp_path / "a.exr.passes")   # removed once the EXR is written


def test_scheduler_address_and_one_progress_bar(runner, reference, tmp_path, capsys):
    import OpenEXR

    from sphere_patch.cli import main

    address = runner.client.scheduler.address
    out = tmp_path / "b.exr"
    assert main(["render", SCENE, "-o", str(out), "--spp", str(SPP), "--resolution",
                 "x".join(map(str, RES)), "--passes", str(PASSES), "--scheduler", address,
                 "--threads", "1"]) == 0
    with OpenEXR.File(str(out)) as f:
        assert np.array_equal(f.channels()["RGB"].pixels, reference)
    err = capsys.readouterr().err
    assert f"{PASSES}/{PASSES}" in err and "M samples/s" in err


def test_merge_is_the_same_in_any_order():
    rng = np.random.default_rng(1)
    images = [rng.random((3, 4, 3), dtype=np.float32) * 10.0 ** k for k in range(-4, 4)]
    ordered = render.merge(images)
    total = PassSum(len(images))
    for k in rng.permutation(len(images)):
        total.add(int(k), images[k])
    assert np.array_equal(total.mean(), ordered)
    assert np.array_equal(ordered, (sum(np.float64(0) + i for i in images) / 8).astype(np.float32))
    with pytest.raises(ValueError, match="twice"):
        total.add(3, images[3])


class CountRenders:
    """Counts render_pass calls in this process; raises KeyboardInterrupt after ``stop``."""

    def __init__(self, monkeypatch, stop=None):
        self.calls, self.stop = 0, stop
        self.real = render.render_pass
        monkeypatch.setattr(render, "render_pass", self)

    def __call__(self, *args):
        self.calls += 1
        return self.real(*args)

    def on_pass(self, k):
        if self.stop is not None and self.calls >= self.stop:
            raise KeyboardInterrupt


def test_an_interrupted_render_resumes_from_its_saved_passes(reference, tmp_path, monkeypatch,
                                                             capsys):
    out = tmp_path / "c.exr"
    count = CountRenders(monkeypatch, stop=2)
    with pytest.raises(KeyboardInterrupt):
        render_here(out, on_pass=count.on_pass)
    saved = sorted(os.listdir(tmp_path / "c.exr.passes"))
    assert saved == ["pass_00000.npy", "pass_00001.npy", "state.json"] and not out.exists()
    count = CountRenders(monkeypatch)
    image = render_here(out)
    assert count.calls == PASSES - 2                # the two saved passes were read, not rendered
    assert np.array_equal(image, reference)
    assert "resuming from 2 saved passes of 4" in capsys.readouterr().out
    assert not os.path.exists(tmp_path / "c.exr.passes")


def test_saved_passes_of_another_render_are_not_used(tmp_path, monkeypatch, capsys):
    out = tmp_path / "d.exr"
    count = CountRenders(monkeypatch, stop=2)
    with pytest.raises(KeyboardInterrupt):
        render_here(out, on_pass=count.on_pass)
    count = CountRenders(monkeypatch)
    with open_runner(threads=1) as here:
        render_file(SCENE, str(out), 2 * SPP, RES, passes=PASSES, progress=False, runner=here)
    assert count.calls == PASSES
    text = capsys.readouterr().out
    assert "saved passes are for another render (spp_pass: 4 then, 8 now)" in text
    assert "starting fresh" in text


def test_a_cluster_run_interrupted_resumes_here_exactly(runner, reference, tmp_path, monkeypatch):
    out = tmp_path / "e.exr"
    done = []

    def stop(k):
        done.append(k)
        if len(done) == 2:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        render_file(SCENE, str(out), SPP, RES, passes=PASSES, progress=False, runner=runner,
                    on_pass=stop)
    count = CountRenders(monkeypatch)
    assert np.array_equal(render_here(out), reference)
    assert count.calls == PASSES - 2


def test_compare_panels_as_tasks_match_the_single_process(runner, tmp_path):
    import OpenEXR

    from sphere_patch.study.compare import compare

    kw = dict(panels=("flat", "paper_true", "reference"), resolution=(32, 24), spp=4, passes=2,
              ss=1, progress=None)
    with open_runner(threads=1) as here:
        a = compare(SCENE, str(tmp_path / "here"), runner=here, **kw)
    b = compare(SCENE, str(tmp_path / "dask"), runner=runner, **kw)
    for p in kw["panels"]:
        for key in ("silhouette_px", "mean_abs_diff", "spp"):
            assert a["panels"][p].get(key) == b["panels"][p].get(key)
        with OpenEXR.File(str(tmp_path / "here" / f"{p}.exr")) as f, \
                OpenEXR.File(str(tmp_path / "dask" / f"{p}.exr")) as g:
            assert np.array_equal(f.channels()["RGB"].pixels, g.channels()["RGB"].pixels)


@pytest.mark.parametrize("args, message", [
    (["--workers", "0"], "--workers must be at least 1, got 0"),
    (["--threads", "0"], "--threads must be at least 1, got 0"),
    (["--passes", "0"], "--passes must be at least 1, got 0"),
    (["--spp", "0"], "--spp must be at least 1, got 0"),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--workers and --scheduler exclude"),
])
def test_bad_options_are_refused_by_name(tmp_path, capsys, args, message):
    from sphere_patch.cli import main

    assert main(["render", SCENE, "-o", str(tmp_path / "x.exr")] + args) == 2
    assert message in capsys.readouterr().err


def test_an_unreachable_scheduler_is_a_clear_error():
    with pytest.raises(sp.SpherePatchError, match="--scheduler tcp://127.0.0.1:1: cannot connect"):
        with cluster.connect("tcp://127.0.0.1:1", timeout="1s"):
            pass


def test_a_shipped_scene_renders_where_its_files_are_gone(runner, tmp_path):
    """--ship: the scene and its mesh travel with the tasks; the workers render them from
    their own copies, bit for bit as the original files render here."""
    import shutil

    from sphere_patch.tools.render import SceneSpec, pass_task
    from sphere_patch.tools.tasks import ship

    folder = tmp_path / "scene"
    (folder / "meshes").mkdir(parents=True)
    shutil.copy(SCENE, folder / "ico.xml")
    shutil.copy(os.path.join(ROOT, "scenes", "meshes", "icosphere.ply"), folder / "meshes")
    shipped = ship(folder / "ico.xml")
    assert sorted(rel for rel, _ in shipped.files) == ["ico.xml", "meshes/icosphere.ply"]
    shutil.rmtree(folder)                              # nobody can read it by path now
    gone = SceneSpec.of(folder / "ico.xml", spp=SPP, resolution=RES)
    image, _ = runner.call(pass_task, gone, 4, 7, runner.share(shipped))
    with open_runner(threads=1) as here:
        want, _ = here.call(pass_task, SceneSpec.of(SCENE, spp=SPP, resolution=RES), 4, 7)
    assert np.array_equal(image, want)


def test_ship_refuses_file_names_it_cannot_follow(tmp_path):
    from sphere_patch.tools.tasks import ship

    xml = tmp_path / "s.xml"
    xml.write_text('<scene version="3.0.0"><default name="m" value="a.obj"/><shape type="obj">'
                   '<string name="filename" value="$m"/></shape></scene>')
    with pytest.raises(sp.SpherePatchError, match="only literal paths relative to the scene"):
        ship(xml)


class KillFirstPass(WorkerPlugin):
    """On every worker: logs each pass task that starts executing (key and pid) to ``log``;
    the first of them, cluster-wide, also announces itself in ``marker`` so that the test
    can kill that worker while the pass runs."""

    name = "test-kill-first-pass"

    def __init__(self, log, marker):
        self.log, self.marker = log, marker

    def transition(self, key, start, finish, **kwargs):
        if finish != "executing" or not str(key).startswith("pass_task"):
            return
        with open(self.log, "a") as f:
            f.write(f"{key} {os.getpid()}\n")
        try:
            fd = os.open(self.marker + ".tmp", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return
        os.write(fd, f"{key} {os.getpid()}".encode())
        os.close(fd)
        os.replace(self.marker + ".tmp", self.marker)


def test_a_worker_killed_mid_render_loses_nothing(runner, reference, tmp_path):
    """A fresh scene spec (another seed) makes every worker load the scene in its first
    pass, so the first pass to start runs for a second or more: the worker is killed inside
    it (SIGKILL from here), Dask runs the pass again elsewhere, and the image is exact."""
    log, marker = str(tmp_path / "starts.log"), str(tmp_path / "first")
    runner.client.register_plugin(KillFirstPass(log, marker))
    killed = []

    def kill_when_marked():
        while not os.path.exists(marker):
            threading.Event().wait(0.01)
        key, pid = open(marker).read().split()
        os.kill(int(pid), signal.SIGKILL)
        killed.append((key, int(pid)))
    killer = threading.Thread(target=kill_when_marked, daemon=True)
    killer.start()
    try:
        with open_runner(threads=1) as here:   # the reference for seed 1000 and shading=vertex
            want = render_file(SCENE, str(tmp_path / "want.exr"), SPP, RES, passes=PASSES,
                               progress=False, runner=here, seed=1000, shading="vertex")
        image = render_file(SCENE, str(tmp_path / "f.exr"), SPP, RES, passes=PASSES,
                            progress=False, runner=runner, seed=1000, shading="vertex")
    finally:
        runner.client.unregister_worker_plugin(KillFirstPass.name)
    killer.join(5)
    assert killed, "no pass task started"
    key, pid = killed[0]
    starts = [line.split() for line in open(log)]
    pids = [int(p) for k, p in starts if k == key]
    assert pids[0] == pid and len(pids) == 2 and pids[1] != pid   # rerun on another process
    assert len(starts) == PASSES + 1
    assert np.array_equal(image, want) and not np.array_equal(image, reference)
