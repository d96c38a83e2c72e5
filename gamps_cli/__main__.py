from gamps_cli.cli import run

run()
