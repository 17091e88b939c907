"""Step times: wall and CPU seconds of named steps, a worker process's CPU counted."""

import subprocess
import sys
import threading
import time

import pytest

from vpsim.core.timing import StepTimes


def _burn(seconds: float) -> None:
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass


def test_steps_add_up_and_count_cpu_and_idle_time_apart():
    times = StepTimes(("busy", "idle", "never"))
    with times.step("busy"):
        _burn(0.1)
    with times.step("busy"):
        _burn(0.1)
    with times.step("idle"):
        time.sleep(0.2)
    times.total()
    assert times.cpu_s["busy"] == pytest.approx(0.2, abs=0.05)
    assert times.wall_s["busy"] >= times.cpu_s["busy"] - 0.02
    assert times.cpu_s["idle"] < 0.05 and times.wall_s["idle"] >= 0.2
    assert times.wall_s["never"] == times.cpu_s["never"] == 0.0
    assert times.wall_s["total"] >= times.wall_s["busy"] + times.wall_s["idle"]
    assert list(times.wall_s) == ["busy", "idle", "never", "total"]


def test_a_waited_for_child_process_counts_as_the_steps_cpu():
    times = StepTimes()
    code = ("import time\nend = time.process_time() + 0.3\n"
            "while time.process_time() < end:\n    pass\n")
    with times.step("worker"):
        subprocess.run([sys.executable, "-c", code], check=True)
    assert times.cpu_s["worker"] >= 0.3


def test_a_step_that_raises_is_still_timed():
    times = StepTimes()
    with pytest.raises(ValueError), times.step("failing"):
        _burn(0.1)
        raise ValueError("boom")
    assert times.cpu_s["failing"] >= 0.07  # os.times counts in ticks of 10 ms


def test_a_thread_clock_counts_only_the_steps_own_thread():
    """With cpu_clock=time.thread_time, a step that sleeps while another thread burns CPU
    counts none of it (the process clock would count it all)."""
    own, process = StepTimes(cpu_clock=time.thread_time), StepTimes()
    burner = threading.Thread(target=_burn, args=(0.3,))
    with own.step("waiting"), process.step("waiting"):
        burner.start()
        burner.join()
    assert own.cpu_s["waiting"] < 0.05
    assert process.cpu_s["waiting"] >= 0.25
