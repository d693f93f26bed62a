"""The real-time core: the clock and RT setup (`rt`), the cycle (`loop`), the supervisor
(`safety`), the recording ring and its writer (`recorder`, `recorder_writer`), the live
change mailbox (`mailbox`) and the one way every side process is started (`sidecar`). The
core imports nothing from the console, the HIL servers, the sweep or identification: they
depend on it, never the other way round."""
