"""Iterative learning control across frames: the law, its Q filter, the safety rule, the store.

An AFM scans the same frame again and again; what stays of the tracking error after feedforward
and feedback is nearly the same every frame. Between frames the runtime
(the frames of a :class:`scanctl.runtime.run.Run`, :func:`scanctl.runtime.frames.play_frames`)
hands the measured error to a :class:`FrameLearner`, which updates the tables the loop plays next.
"""

from scanctl.learning.frames import FrameLearner
from scanctl.learning.law import IlcLaw, build_law
from scanctl.learning.qfilter import butterworth_q, robust_q
from scanctl.learning.safety import limit_table
from scanctl.learning.store import TableStore, check_start_table

__all__ = ["FrameLearner", "IlcLaw", "build_law", "butterworth_q", "robust_q", "limit_table", "TableStore",
           "check_start_table"]
