"""The servo cycle: the cycle clock, the cyclic CSP loop and the run log it feeds."""
