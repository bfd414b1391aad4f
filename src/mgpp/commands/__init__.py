"""The `mgpp` subcommands, grouped by the stage they drive: each module's `add_<command>_parser(sub)` adds
one subcommand's parser with its handler as `func` (`mgpp.cli` assembles them in `--help`'s order)."""
