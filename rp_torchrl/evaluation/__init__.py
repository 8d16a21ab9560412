"""The paper's test phase: the evaluation protocol, its results and figures."""

from .protocol import MODES, EvalConfig, check_compatible, run_protocol
from .results import DEFAULT_REPORT_EPISODES, ProtocolResults
from .returns import ExpectedReturns

__all__ = ["DEFAULT_REPORT_EPISODES", "MODES", "EvalConfig", "ExpectedReturns", "ProtocolResults", "check_compatible",
           "run_protocol"]
