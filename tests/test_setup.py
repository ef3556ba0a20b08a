"""scripts/setup_llvm.sh, the libLLVM choice of the Quickstart, driven against fake apt-cache,
apt-get, id and sudo commands on PATH (nothing is installed; PATH holds only the fakes).

The fake apt-cache prints a large policy report (as the real one does for a package with many
versions), so a pipeline that stops reading early (`apt-cache policy | grep -q`, which under
pipefail fails with SIGPIPE) would be caught here."""

import os
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "setup_llvm.sh"

APT_CACHE = r"""#!/bin/bash
# fake: apt-cache policy libllvmN -> a candidate iff N is listed in $FAKE/offered
[ "$1" = policy ] || exit 100
offered=" $(<"$FAKE/offered") "
v=${2#libllvm}
printf '%s:\n  Installed: (none)\n' "$2"
if [[ $offered == *" $v "* ]]; then
  printf '  Candidate: 1:%s.1.7-3\n  Version table:\n' "$v"
  for i in $(seq 1 4000); do printf '     1:%s.0.%d-1 500 http://deb.example/debian stable/main\n' "$v" "$i"; done
else
  printf '  Candidate: (none)\n'
fi
"""

APT_GET = r"""#!/bin/bash
# fake: log the call; update publishes $FAKE/offered_after_update; install may fail once
echo "apt-get $*" >> "$FAKE/log"
if [ "$1" = update ] && [ -f "$FAKE/offered_after_update" ]; then
  printf '%s' "$(<"$FAKE/offered_after_update")" > "$FAKE/offered"
fi
if [[ " $* " == *" install "* ]] && [ -f "$FAKE/install_fails_once" ]; then
  mv "$FAKE/install_fails_once" "$FAKE/install_failed"; exit 100
fi
exit 0
"""

ID = r"""#!/bin/bash
[ "$1" = -u ] && { printf '%s\n' "$(<"$FAKE/uid")"; exit 0; }
exit 1
"""

SUDO = r"""#!/bin/bash
# fake passwordless sudo: -n CMD... runs CMD
echo "sudo $*" >> "$FAKE/log"
[ "$1" = -n ] && shift
[ -f "$FAKE/sudo_denies" ] && exit 1
"$@"
"""

UNAME = "#!/bin/bash\necho Linux\n"


def fake_system(tmp_path, scripts, tools):
    """``(fake, bin)`` folders under ``tmp_path``: ``bin`` holds the fake commands
    ``scripts`` (name -> text) and links to the real ``tools`` (used as ``sudo env ...`` and by
    the fakes), and nothing else, for PATH; ``fake`` is where the fakes keep their state."""
    fake, bin_ = tmp_path / "fake", tmp_path / "bin"
    fake.mkdir()
    bin_.mkdir()
    for name, text in scripts.items():
        (bin_ / name).write_text(text)
        (bin_ / name).chmod(0o755)
    for tool in tools:
        os.symlink(subprocess.check_output(["bash", "-c", f"command -v {tool}"], text=True).strip(),
                   bin_ / tool)
    return fake, bin_


def run_setup(tmp_path, offered, *, after_update=None, uid=0, sudo=False, sudo_denies=False,
              install_fails_once=False, force=True, extra_env=None):
    scripts = {"apt-cache": APT_CACHE, "apt-get": APT_GET, "id": ID, "uname": UNAME}
    if sudo:
        scripts["sudo"] = SUDO
    fake, bin_ = fake_system(tmp_path, scripts, ("env", "seq", "mv"))
    (fake / "offered").write_text(" ".join(map(str, offered)))
    if after_update is not None:
        (fake / "offered_after_update").write_text(" ".join(map(str, after_update)))
    (fake / "uid").write_text(str(uid))
    (fake / "log").write_text("")
    if sudo_denies:
        (fake / "sudo_denies").write_text("")
    if install_fails_once:
        (fake / "install_fails_once").write_text("")
    env = {"PATH": str(bin_), "FAKE": str(fake), "HOME": str(tmp_path)}
    if force:
        env["SPHERE_PATCH_REINSTALL_LLVM"] = "1"
    env.update(extra_env or {})
    bash = subprocess.check_output(["bash", "-c", "command -v bash"], text=True).strip()
    proc = subprocess.run([bash, str(SCRIPT)], env=env, capture_output=True, text=True,
                          timeout=60)
    log = (fake / "log").read_text().splitlines()
    return proc, log


def installs(log):
    return [line.split()[-1] for line in log if " install " in f" {line} "]


@pytest.mark.parametrize("offered, chosen", [([16, 17, 19], "libllvm19"),
                                             ([20, 19, 18], "libllvm20"),
                                             ([16], "libllvm16"),
                                             ([14, 15, 17], "libllvm17")])
def test_the_newest_offered_version_is_installed_as_root(tmp_path, offered, chosen):
    proc, log = run_setup(tmp_path, offered)
    assert proc.returncode == 0, proc.stderr
    assert installs(log) == [chosen]
    assert not any("update" in line for line in log)   # the lists offered one: no refresh
    assert f"installing {chosen}" in proc.stderr


def test_lists_are_refreshed_when_they_offer_none(tmp_path):
    proc, log = run_setup(tmp_path, [], after_update=[18, 16])
    assert proc.returncode == 0, proc.stderr
    assert log[0].startswith("apt-get update")
    assert installs(log) == ["libllvm18"]


def test_a_failed_install_refreshes_the_lists_and_retries(tmp_path):
    proc, log = run_setup(tmp_path, [19], install_fails_once=True)
    assert proc.returncode == 0, proc.stderr
    assert installs(log) == ["libllvm19", "libllvm19"]
    assert any(line.startswith("apt-get update") for line in log)


def test_no_candidate_at_all_fails_clearly(tmp_path):
    proc, log = run_setup(tmp_path, [14, 15], after_update=[14, 15])
    assert proc.returncode == 1
    assert "none of libllvm20, 19, 18, 17, 16" in proc.stderr
    assert "DRJIT_LIBLLVM_PATH" in proc.stderr
    assert installs(log) == []


def test_without_root_or_sudo_it_says_what_to_run(tmp_path):
    proc, log = run_setup(tmp_path, [17, 18], uid=1000)
    assert proc.returncode == 1
    assert "apt-get install -y libllvm18" in proc.stderr and "root" in proc.stderr
    assert log == []                       # nothing was attempted


def test_sudo_that_asks_for_a_password_counts_as_no_root(tmp_path):
    proc, log = run_setup(tmp_path, [19], uid=1000, sudo=True, sudo_denies=True)
    assert proc.returncode == 1
    assert "apt-get install -y libllvm19" in proc.stderr
    assert installs(log) == []


def test_passwordless_sudo_is_used(tmp_path):
    proc, log = run_setup(tmp_path, [19], uid=1000, sudo=True)
    assert proc.returncode == 0, proc.stderr
    assert any(line.startswith("sudo -n env DEBIAN_FRONTEND=noninteractive apt-get install")
               for line in log)
    assert installs(log)[-1] == "libllvm19"


def test_a_present_library_is_left_alone_unless_forced(tmp_path):
    lib = tmp_path / "libLLVM-19.so"
    lib.write_text("")
    proc, log = run_setup(tmp_path, [19], force=False, extra_env={"DRJIT_LIBLLVM_PATH": str(lib)})
    assert proc.returncode == 0 and log == []
    (tmp_path / "fake").rename(tmp_path / "fake0")
    (tmp_path / "bin").rename(tmp_path / "bin0")
    proc, log = run_setup(tmp_path, [19], force=True, extra_env={"DRJIT_LIBLLVM_PATH": str(lib)})
    assert proc.returncode == 0 and installs(log) == ["libllvm19"]
