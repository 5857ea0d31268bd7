"""The CAN VM runner's host side: the job script and its exit status, the mirror lookup, route selection.

The guest itself is exercised by ``make test-socketcan`` (the SocketCAN tests run inside it)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from ci.canvm import __main__ as canvm_main
from ci.canvm import route, uml
from ci.canvm.common import NO_STATUS, REQUIRE_ENV, VM_ENV, Job, VmSetupError, guest_env, system_mirror


def test_job_script_runs_the_command_in_its_folder_and_records_the_status(tmp_path: Path) -> None:
    job = Job.create(tmp_path / "jobs")
    work = tmp_path / "a folder"
    work.mkdir()
    env = {"GREETING": 'it\'s "quoted" $HOME'}
    job.write_script(["sh", "-c", 'printf %s "$GREETING" > out.txt; pwd >> out.txt; exit 7'], work, env)
    assert job.status() is None  # nothing ran yet: no status, never a success
    subprocess.run(["sh", str(job.script)], check=True, env={"PATH": "/usr/bin:/bin"})
    assert job.status() == 7
    text = (work / "out.txt").read_text()
    assert text == f'it\'s "quoted" $HOME{work}\n'
    job.remove()
    assert not job.path.exists()


def test_job_script_reports_a_missing_folder(tmp_path: Path) -> None:
    job = Job.create(tmp_path)
    job.write_script(["true"], tmp_path / "missing", {})
    done = subprocess.run(["sh", str(job.script)], capture_output=True, text=True, check=False)
    assert "no such folder in the guest" in done.stdout
    assert job.status() == 126


def test_guest_env_marks_the_vm_and_requires_socketcan(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", "/x/bin:/usr/bin")
    monkeypatch.setenv("SECRET_TOKEN", "not passed")
    env = guest_env({"EXTRA": "1"}, "uml")
    assert env["PATH"] == "/x/bin:/usr/bin" and env["EXTRA"] == "1"
    assert env[REQUIRE_ENV] == "1" and env[VM_ENV] == "uml"
    assert "SECRET_TOKEN" not in env


def test_mirror_comes_from_the_systems_own_sources(tmp_path: Path) -> None:
    parts = tmp_path / "sources.list.d"
    parts.mkdir()
    (parts / "debian.sources").write_text(
        "Types: deb\nURIs: http://mirror.example/debian-security\nSuites: bookworm-security\n\n"
        "Types: deb\nURIs: http://mirror.example/debian/\nSuites: bookworm\n"
    )
    assert system_mirror(tmp_path) == "http://mirror.example/debian"
    (parts / "debian.sources").unlink()
    (tmp_path / "sources.list").write_text("# comment\ndeb [arch=amd64] http://other.example/debian bookworm main\n")
    assert system_mirror(tmp_path) == "http://other.example/debian"
    (tmp_path / "sources.list").unlink()
    with pytest.raises(VmSetupError, match="no Debian mirror"):
        system_mirror(tmp_path)


def test_auto_route_falls_back_and_names_both_failures(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from ci.canvm import qemu

    def no_uml(cache: Path, log: object) -> object:
        raise VmSetupError("user-mode-linux 6.12um1 is older than 6.13")

    def no_qemu(cache: Path, log: object) -> object:
        raise VmSetupError("qemu-system-x86_64 not installable")

    monkeypatch.setattr(uml, "prepare", no_uml)
    monkeypatch.setattr(qemu, "prepare", no_qemu)
    said: list[str] = []
    with pytest.raises(VmSetupError, match=r"uml: user-mode-linux 6\.12um1.*qemu-tcg: qemu-system-x86_64") as exc:
        route.prepare("auto", tmp_path, said.append)
    assert "no VM with CAN" in str(exc.value)
    assert any("falling back to QEMU/TCG" in s for s in said)
    with pytest.raises(VmSetupError, match="unknown VM route 'kvm'"):
        route.prepare("kvm", tmp_path, said.append)


def test_setup_failure_is_a_failing_exit_status(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def broken(name: str, cache: Path, log: object) -> object:
        raise VmSetupError("apt-get update failed (100): no network")

    monkeypatch.setattr(canvm_main, "prepare", broken)
    assert canvm_main.main(["--", "true"]) == canvm_main.SETUP_FAILED != 0
    assert "FAILED to set up a VM with CAN: apt-get update failed (100): no network" in capsys.readouterr().err


def test_uml_version_gate() -> None:
    assert uml._version_tuple("7.2um1") == (7, 2) >= uml.MIN_VERSION
    assert uml._version_tuple("6.12um1+b22") == (6, 12) < uml.MIN_VERSION


def test_apt_steps_retry_a_network_hiccup_then_name_the_failure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ci.canvm import common

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    count = tmp_path / "count"
    fake = bin_dir / "apt-get"
    # Fails (exit 100, apt's network error) until it has been called ``$OK_AFTER`` times.
    fake.write_text(
        "#!/bin/sh\n"
        f"n=$(cat {count} 2>/dev/null || echo 0); n=$((n + 1)); echo $n > {count}\n"
        'if [ "$n" -lt "$OK_AFTER" ]; then\n'
        '  echo "E: Failed to fetch http://mirror/x  Temporary failure" >&2; exit 100\n'
        "fi\n"
        'echo "fetched $*"\n'
    )
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:/usr/bin:/bin")
    monkeypatch.setattr("ci.canvm.common.time.sleep", lambda s: None)
    said: list[str] = []
    apt = common.AptDownloads(tmp_path / "apt", ("bookworm",), said.append)
    (tmp_path / "apt" / "debs").mkdir(parents=True)
    monkeypatch.setenv("OK_AFTER", "3")
    assert apt._apt("update").strip() == "fetched update"
    assert len(said) == 2 and "Temporary failure" in said[0]
    count.unlink()
    monkeypatch.setenv("OK_AFTER", "99")
    with pytest.raises(VmSetupError, match=r"apt-get update failed \(100\) 3 times: E: Failed to fetch"):
        apt._apt("update")


def test_a_guest_that_hangs_is_killed_with_its_whole_process_group(tmp_path: Path) -> None:
    """The timeout path: a stand-in kernel that never powers off (and has a helper process, as UML has)."""
    root = tmp_path / "uml"
    (root / "tree" / "usr" / "lib" / "uml" / "modules" / "7.2.7" / "kernel").mkdir(parents=True)
    kernel = root / "linux.uml"
    marker = "31.4159"
    kernel.write_text(f"#!/bin/sh\nsleep {marker} &\nsleep {marker}\n")
    kernel.chmod(0o755)
    said: list[str] = []
    status = uml.UmlBackend(root).run(["true"], tmp_path, {}, 1.0, said.append)
    assert status == NO_STATUS
    assert any("timed out after 1 s" in s for s in said)
    left = subprocess.run(["pgrep", "-f", f"sleep {marker}"], capture_output=True, text=True, check=False)
    assert left.stdout == "", f"left running: {left.stdout}"
    assert not list((root.parent / "jobs").glob("job-*"))  # the job folder is removed too


def test_a_guest_that_writes_no_status_is_a_failure(tmp_path: Path) -> None:
    root = tmp_path / "uml"
    (root / "tree" / "usr" / "lib" / "uml" / "modules" / "7.2.7" / "kernel").mkdir(parents=True)
    kernel = root / "linux.uml"
    kernel.write_text("#!/bin/sh\necho 'Kernel panic - not syncing'\nexit 0\n")  # "powers off" without running
    kernel.chmod(0o755)
    said: list[str] = []
    assert uml.UmlBackend(root).run(["true"], tmp_path, {}, 10.0, said.append) == NO_STATUS
    assert any("wrote no exit status" in s for s in said)


def test_two_uml_guests_share_no_file(tmp_path: Path) -> None:
    """Everything a guest opens for writing on the host is in its own job folder: the block device UML flocks
    (a shared /dev/null made the second of two concurrent guests panic) and its uml_dir (pid, mconsole socket)."""
    from ci.canvm.common import Job
    from ci.canvm.uml import UmlBackend, pick_cpu

    (tmp_path / "uml" / "tree" / "usr" / "lib" / "uml" / "modules" / "7.2.7" / "kernel").mkdir(parents=True)
    backend = UmlBackend(tmp_path / "uml")
    jobs = [Job.create(tmp_path / "jobs") for _ in range(2)]
    cmds = [backend.command(job, job.path / "init.sh") for job in jobs]
    for job, cmd in zip(jobs, cmds, strict=True):
        host_paths = [arg.split("=", 1)[1] for arg in cmd if arg.startswith(("ubd", "uml_dir="))]
        assert len(host_paths) == 2, cmd
        assert all(Path(p).is_relative_to(job.path) for p in host_paths), cmd
        assert "/dev/null" not in " ".join(cmd)
    assert not set(cmds[0]) & {a for a in cmds[1] if a.startswith(("ubd", "uml_dir="))}
    assert pick_cpu(0.01) in os.sched_getaffinity(0)
