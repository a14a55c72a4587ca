"""What to scan and what the instrument is: the job (:mod:`.job`) and the scanner (:mod:`.scanner`),
with every section of the scanner file declared here, once: :mod:`.controller`, :mod:`.loop`,
:mod:`.limits`, :mod:`.daemon` (the plant's ``sensor``, ``dac`` and ``backend`` sections are
declared in ``plant_sim``, below). The bottom layer of scanctl: it imports no other subpackage,
so every stage can read its own section from here."""

__all__: list[str] = []
