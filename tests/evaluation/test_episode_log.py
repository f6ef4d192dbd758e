import json

import pytest

from forge_tree.evaluation.episode_log import EpisodeLog

HEADER = {"task": "StackCube-v1", "variant": "mctd", "budget": 16, "options": {"policy": {"eta": 1.0}}}


def test_records_come_back_in_order_and_the_header_guards_them(tmp_path):
    path = tmp_path / "mctd_b16.episodes.jsonl"
    run = EpisodeLog(path, HEADER)
    assert run.load() == []
    run.start([])
    for seed in (100000, 100001):
        run.append({"seed": seed, "plan_times": [0.5, 0.25], "frames": object()})  # frames are never logged
    assert EpisodeLog(path, HEADER).load() == [{"seed": s, "plan_times": [0.5, 0.25]} for s in (100000, 100001)]
    other = {**HEADER, "options": {"policy": {"eta": 0.0}}}
    with pytest.raises(ValueError, match=r"other options \(options\.policy\.eta: 1\.0 there, 0\.0 here\)"):
        EpisodeLog(path, other).load()


def test_notes_are_written_beside_the_header_and_not_compared(tmp_path):
    path = tmp_path / "run.episodes.jsonl"
    EpisodeLog(path, HEADER, notes={"processes": 2}).append({"seed": 1})
    assert json.loads(path.read_text().splitlines()[0]) == {"header": HEADER, "notes": {"processes": 2}}
    assert EpisodeLog(path, HEADER, notes={"processes": 1}).load() == [{"seed": 1}]  # another processes: the same run
    assert EpisodeLog(path, HEADER).load() == [{"seed": 1}]


def test_start_rewrites_the_log_with_the_records_kept(tmp_path):
    path = tmp_path / "run.episodes.jsonl"
    run = EpisodeLog(path, HEADER)
    for seed in range(3):
        run.append({"seed": seed})
    run.start(run.load()[:1])  # a rerun asked for fewer episodes
    assert EpisodeLog(path, HEADER).load() == [{"seed": 0}]
    assert not path.with_name(path.name + ".tmp").exists()


def test_a_last_line_cut_short_is_dropped_a_damaged_one_elsewhere_is_refused(tmp_path):
    path = tmp_path / "run.episodes.jsonl"
    header = json.dumps({"header": HEADER})
    path.write_text(f'{header}\n{{"seed": 0}}\n{{"seed": 1, "succ')
    assert EpisodeLog(path, HEADER).load() == [{"seed": 0}]
    path.write_text(f'{header}\n{{"seed": 0, "succ\n{{"seed": 1}}\n')
    with pytest.raises(ValueError, match="line 2 is not JSON"):
        EpisodeLog(path, HEADER).load()


def test_a_file_that_is_not_a_log_is_refused(tmp_path):
    path = tmp_path / "run.episodes.jsonl"
    path.write_text('{"seed": 0}\n')
    with pytest.raises(ValueError, match="not an episode log"):
        EpisodeLog(path, HEADER).load()


def test_remove(tmp_path):
    run = EpisodeLog(tmp_path / "run.episodes.jsonl", HEADER)
    run.append({"seed": 0})
    run.remove()
    run.remove()  # already gone: no error
    assert run.load() == []
