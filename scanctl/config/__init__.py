"""What to scan and what the instrument is: the job (:mod:`.job`) and the scanner (:mod:`.scanner`)."""

__all__: list[str] = []
