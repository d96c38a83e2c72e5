from gamps_cli.cli import main

main()
