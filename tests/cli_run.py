"""`run_cli(argv, capsys)`: the CLI in-process, as the tests call it: (exit code, stdout, stderr)."""


def run_cli(argv, capsys):
    from twin.cli import main

    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err
