"""The ``espin`` process ends without the interpreter's teardown, and loses nothing by it: piped
output arrives whole, the exit code is the command's, atexit handlers run, and a running
non-daemon thread is waited for (then the ordinary exit is taken)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap


def _python(code: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args], capture_output=True, text=True,
                          timeout=120)


def test_piped_output_arrives_whole_and_the_exit_code_is_the_command_s():
    done = subprocess.run([sys.executable, "-m", "planner.cli", "robot", "fk", "--theta1-deg", "20",
                           "--theta2-deg", "-10", "--json"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0
    assert set(json.loads(done.stdout)) >= {"tip_mm", "tip_dir"}
    bad = subprocess.run([sys.executable, "-m", "planner.cli", "plan", "--target", "NOPE", "--out", "unused"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stdout == ""
    assert len(bad.stderr.strip().splitlines()) == 1 and "NOPE" in bad.stderr


def test_atexit_handlers_run_and_unflushed_output_is_kept(tmp_path):
    mark = tmp_path / "atexit"
    done = _python("""
        import atexit, sys
        from pathlib import Path
        from planner.cli.console import end_process
        atexit.register(lambda: Path(sys.argv[1]).write_text("ran"))
        sys.stdout.write("no newline, never flushed")
        end_process(3)
    """, str(mark))
    assert done.returncode == 3
    assert done.stdout == "no newline, never flushed"
    assert mark.read_text() == "ran"


def test_a_running_non_daemon_thread_is_waited_for(tmp_path):
    mark = tmp_path / "thread"
    done = _python("""
        import sys, threading, time
        from pathlib import Path
        from planner.cli.console import end_process
        def late():
            time.sleep(0.5)
            Path(sys.argv[1]).write_text("finished")
        threading.Thread(target=late).start()
        end_process(4)
    """, str(mark))
    assert done.returncode == 4
    assert mark.read_text() == "finished"
