"""reloc.log: what a command shows (messages, progress bars) follows --quiet; warnings always show."""

import io
import logging
import sys

import pytest

from reloc import log


@pytest.fixture(autouse=True)
def restore_level():
    root = log.logger()
    level = root.level
    yield
    root.setLevel(level)


def test_messages_and_bars_follow_quiet(capsys):
    log.configure()
    log.logger("reloc.some.module").info("exporting the graph")
    assert capsys.readouterr().err == "exporting the graph\n"
    with log.progress(range(3), desc="epochs") as bar:
        assert bar.disable is False
    assert "epochs" in capsys.readouterr().err

    log.configure(quiet=True)
    log.logger("reloc.some.module").info("exporting the graph")
    log.logger("reloc.some.module").warning("running the model with torch")
    with log.progress(range(3), desc="epochs") as bar:
        assert bar.disable is True
    assert capsys.readouterr().err == "warning: running the model with torch\n"


def test_configuring_twice_prints_each_message_once(capsys):
    log.configure()
    log.configure()
    log.logger("reloc.x").info("once")
    assert capsys.readouterr().err == "once\n"


def test_a_message_reaches_the_current_stderr_not_the_one_at_set_up(monkeypatch):
    """Tests and notebooks swap sys.stderr: the handler must not keep the first one."""
    log.configure()
    swapped = io.StringIO()
    monkeypatch.setattr(sys, "stderr", swapped)
    log.logger("reloc.x").info("after the swap")
    assert swapped.getvalue() == "after the swap\n"


def test_a_library_user_who_sets_the_level_gets_the_bars():
    log.logger().setLevel(logging.INFO)
    assert log.showing_progress()
    log.logger().setLevel(logging.WARNING)
    assert not log.showing_progress()
