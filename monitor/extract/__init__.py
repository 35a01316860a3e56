"""From raw probe waveforms and a keyphasor to 1x vectors (docs/extract.md).

Pure numerics over numpy arrays: keyphasor edges (:mod:`.keyphasor`), order-tracked
harmonics per revolution (:mod:`.order`), vectors with quality flags (:mod:`.vectors`),
slow-roll compensation (:mod:`.slowroll`).
"""

from monitor.extract.errors import ExtractError
from monitor.extract.keyphasor import KeyphasorEdges, Revolutions, detect_edges, revolutions
from monitor.extract.slowroll import SlowRoll, compensate, compensate_samples, parse_slow_roll, slow_roll_vectors
from monitor.extract.vectors import FLAGS, Extraction, ProbeSignal, ProbeVectors, extract, flag_names

__all__ = ["ExtractError", "KeyphasorEdges", "Revolutions", "detect_edges", "revolutions", "SlowRoll", "compensate",
           "compensate_samples", "parse_slow_roll", "slow_roll_vectors", "FLAGS", "Extraction", "ProbeSignal",
           "ProbeVectors", "extract", "flag_names"]
