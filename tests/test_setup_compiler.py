"""scripts/setup_compiler.sh (the C++ compiler for the native shape) driven against fake
apt-get, id and sudo commands on PATH, as tests/test_setup.py drives setup_llvm.sh; and the
native build's own refusal when its tools are missing."""

import subprocess
from pathlib import Path

import pytest

from test_setup import APT_GET, ID, SUDO, UNAME, fake_system

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "setup_compiler.sh"
GXX = "#!/bin/bash\necho 'g++ (fake) 12.2.0'\n"


def run(tmp_path, *, uid=0, sudo=False, sudo_denies=False, have_gxx=False, force=False,
        install_fails_once=False):
    scripts = {"apt-get": APT_GET, "id": ID, "uname": UNAME}
    if sudo:
        scripts["sudo"] = SUDO
    if have_gxx:
        scripts["g++"] = GXX
    fake, bin_ = fake_system(tmp_path, scripts, ("env", "mv"))
    (fake / "uid").write_text(str(uid))
    (fake / "log").write_text("")
    if sudo_denies:
        (fake / "sudo_denies").write_text("")
    if install_fails_once:
        (fake / "install_fails_once").write_text("")
    env = {"PATH": str(bin_), "FAKE": str(fake), "HOME": str(tmp_path)}
    if force:
        env["SPHERE_PATCH_REINSTALL_COMPILER"] = "1"
    bash = subprocess.check_output(["bash", "-c", "command -v bash"], text=True).strip()
    proc = subprocess.run([bash, str(SCRIPT)], env=env, capture_output=True, text=True,
                          timeout=60)
    return proc, (fake / "log").read_text().splitlines()


def installs(log):
    return [line.split()[-1] for line in log if " install " in f" {line} "]


def test_a_missing_compiler_is_installed_as_root(tmp_path):
    proc, log = run(tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert installs(log) == ["g++"] and "installing g++" in proc.stderr


def test_a_present_compiler_is_left_alone_unless_forced(tmp_path):
    proc, log = run(tmp_path, have_gxx=True)
    assert proc.returncode == 0 and log == []
    (tmp_path / "again").mkdir()
    proc, log = run(tmp_path / "again", have_gxx=True, force=True)
    assert proc.returncode == 0 and installs(log) == ["g++"]


def test_a_failed_install_refreshes_the_lists_and_retries(tmp_path):
    proc, log = run(tmp_path, install_fails_once=True)
    assert proc.returncode == 0, proc.stderr
    assert installs(log) == ["g++", "g++"]
    assert any(line.startswith("apt-get update") for line in log)


def test_without_root_or_sudo_it_says_what_to_run(tmp_path):
    proc, log = run(tmp_path, uid=1000)
    assert proc.returncode == 1
    assert "apt-get install -y g++" in proc.stderr and "root" in proc.stderr
    assert log == []


def test_passwordless_sudo_is_used_and_a_denying_one_is_no_root(tmp_path):
    proc, log = run(tmp_path, uid=1000, sudo=True)
    assert proc.returncode == 0, proc.stderr
    assert any(line.startswith("sudo -n env DEBIAN_FRONTEND=noninteractive apt-get install")
               for line in log)
    (tmp_path / "b").mkdir()
    proc, log = run(tmp_path / "b", uid=1000, sudo=True, sudo_denies=True)
    assert proc.returncode == 1 and installs(log) == []


def test_the_native_build_names_what_is_missing(monkeypatch, tmp_path):
    from sphere_patch import native

    monkeypatch.setattr(native, "BUILD_DIR", tmp_path)       # nothing built there
    monkeypatch.setattr(native, "_compiler", lambda: None)
    with pytest.raises(native.NativeError, match=r"a C\+\+ compiler \(g\+\+\).*setup\.sh"):
        native.build()
    monkeypatch.setattr(native, "library_path", lambda: tmp_path / "plugins" / "none.so")
    native.load.cache_clear()
    try:
        with pytest.raises(native.NativeError, match="not built.*setup.sh"):
            native.load()
    finally:
        native.load.cache_clear()
