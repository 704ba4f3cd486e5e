"""The orthoglide command line: a thin shell over the stages' Python API."""
