"""The machine a job runs on: CPU threads (:mod:`.threads`), progress a log file can show
(:mod:`.progress`) and files written so that a crash never leaves half of one (:mod:`.files`)."""
