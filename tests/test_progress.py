"""Progress bars: on a terminal only (polyhop.progress)."""

from __future__ import annotations

from polyhop import progress as pg


def test_quiet_when_stderr_is_not_a_terminal(monkeypatch, capsys):
    monkeypatch.delenv("POLYHOP_PROGRESS", raising=False)
    assert list(pg.progress(range(5), "counting")) == [0, 1, 2, 3, 4]
    with pg.counter("chunks", 10) as bar:
        bar.update(10)
    assert capsys.readouterr().err == ""  # pytest's stderr is no terminal: nothing in a log


def test_forced_on_and_off(monkeypatch, capsys):
    monkeypatch.setenv("POLYHOP_PROGRESS", "1")
    assert pg.enabled()
    assert sum(pg.progress(range(4), "counting", unit="thing")) == 6
    err = capsys.readouterr().err
    assert "counting" in err and "4/4" in err
    monkeypatch.setenv("POLYHOP_PROGRESS", "0")
    assert not pg.enabled()


def test_train_never_overwrites_by_default(tmp_path):
    from polyhop.tools.train import new_weights_path

    first = new_weights_path(tmp_path)
    assert first.parent == tmp_path and first.name.startswith("promptable-")
    first.write_bytes(b"x")
    second = new_weights_path(tmp_path)
    assert second != first and not second.exists()
