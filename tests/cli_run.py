"""`run_cli(argv, capsys)`: the CLI in-process, as the tests call it: (exit code, stdout, stderr).
`refused(capsys, argv)`: the stderr of a command that must be refused with exit 2."""


def run_cli(argv, capsys):
    from twin.cli import main

    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def refused(capsys, argv):
    """stderr of a command refused with exit 2 (by argparse, which exits, or by the command)."""
    from twin.cli import main

    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2, err
    return err
