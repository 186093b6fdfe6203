"""`view --help` says that a long session's memory grows (a new diagram per episode, which
pydrake never frees: ~3 MB an episode, measured), and what to do about it."""

import argparse


def test_view_help_says_memory_grows_per_episode():
    from twin import cmd_view

    parser = argparse.ArgumentParser()
    cmd_view.add_arguments(parser)
    text = " ".join(parser.format_help().split())
    assert "Drake issue #22515" in text and "about 3 MB an episode" in text
    assert "Restart `view` for a long session" in text
