"""The machine a job runs on: CPU threads (:mod:`.threads`), the C allocator's reuse of freed
memory (:mod:`.allocator`), progress a log file can show (:mod:`.progress`) and files written so
that a crash never leaves half of one (:mod:`.files`)."""
