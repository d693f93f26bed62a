"""Hostile test peers written from the protocol specs alone: nothing here imports ehss_rt."""
