"""Running a job: the pre-run checks shared by check and run, bring-up, streaming, bring-down."""
