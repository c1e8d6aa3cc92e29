"""The `pointact` command line: the only room that parses arguments."""
