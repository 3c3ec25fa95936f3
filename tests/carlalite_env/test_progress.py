import sys

from carlalite_env.progress import NullProgress, progress_bar


def test_progress_bar_without_tqdm_prints_nothing_and_iterates(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tqdm", None)  # importing tqdm now raises ImportError
    bar = progress_bar([1, 2, 3], total=3, desc="x")
    assert isinstance(bar, NullProgress) and list(bar) == [1, 2, 3]
    with progress_bar(total=5) as b:
        b.update(1)
        b.set_postfix_str("stage")
    assert list(b) == [] and capsys.readouterr().err == ""


def test_progress_bar_with_tqdm_is_a_tqdm():
    from tqdm import tqdm

    bar = progress_bar(range(2), disable=True)
    assert isinstance(bar, tqdm) and list(bar) == [0, 1]
