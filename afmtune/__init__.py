"""The ``afmtune`` command line: a thin dispatcher over afmcore, server and frontend."""
