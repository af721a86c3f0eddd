"""The stage clock behind ``flair-rec bench train``'s table."""

from __future__ import annotations

import time

from flair_rec.profiling import StageClock, StageTime, stage_table


def _spin(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_stages_count_only_while_recording_and_nest_by_path():
    clock = StageClock()
    with clock.stage("update"):  # off: nothing is kept
        pass
    assert clock.stages == {}
    with clock.recording() as stages:
        for _ in range(3):
            with clock.stage("update"):
                with clock.stage("update/critic/forward"):
                    _spin(0.002)
                with clock.stage("update/critic/backward"):
                    _spin(0.004)
    assert not clock.enabled and set(stages) == {"update", "update/critic/forward",
                                                 "update/critic/backward"}
    assert stages["update"].calls == 3
    forward, backward = stages["update/critic/forward"], stages["update/critic/backward"]
    assert 0.006 <= forward.cpu_s <= backward.cpu_s <= stages["update"].cpu_s


def test_table_adds_parents_and_the_rest_of_each_stage():
    stages = {"update": StageTime(2, 0.010, 0.020),
              "update/critic/forward": StageTime(2, 0.002, 0.004),
              "update/critic/backward": StageTime(2, 0.004, 0.008),
              "act": StageTime(2, 0.001, 0.001)}
    rows = {line.split("|")[1].replace("&nbsp;", "").strip(): line.split("|")[2:6]
            for line in stage_table(stages, per=2).splitlines()[2:]}
    assert list(rows) == ["act", "update", "critic", "backward", "forward", "(rest)"]
    assert [float(v) for v in rows["critic"][:3]] == [1.0, 3.0, 6.0]  # the sum of its two
    assert [float(v) for v in rows["(rest)"][1:3]] == [2.0, 4.0]  # 10 - 6 ms of CPU, 2 steps
    assert rows["critic"][3].strip() == "60%" and rows["forward"][3].strip() == "33%"
