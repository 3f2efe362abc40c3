"""The scan store: recordings indexed once onto disk (``index``), read a scan at a time
(``scan_store``), with pairs mined into it (``pairs``)."""
