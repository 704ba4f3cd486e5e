"""Reports: comparing the redundancy strategies on a job, with figures."""
