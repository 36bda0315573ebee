"""The paper's published numbers (UPQ Table 1: average raw returns after 200k online steps)."""

from __future__ import annotations

METHODS = ("CQL", "Off2OnRL", "UPQ b=0.1", "UPQ b=0.01", "UPQ b=0.001")

TABLE1 = {
    "halfcheetah-random": (2455.2, 11474.5, 11068.6, 11172.4, 11280.5),
    "hopper-random": (323.5, 3213.0, 945.3, 2622.6, 2967.8),
    "walker2d-random": (372.2, 2706.1, 2224.1, 3190.8, 2759.2),
    "halfcheetah-medium": (5171.1, 10049.7, 10364.9, 10847.9, 10668.2),
    "hopper-medium": (1973.4, 3279.7, 3416.8, 3361.3, 3424.1),
    "walker2d-medium": (3288.4, 4638.5, 4356.5, 4736.9, 4971.2),
    "halfcheetah-medium-replay": (5214.0, 10413.4, 10118.3, 10600.4, 10313.2),
    "hopper-medium-replay": (1698.8, 3521.6, 3195.2, 3206.7, 3440.4),
    "walker2d-medium-replay": (3142.1, 4760.9, 4505.2, 4750.9, 5100.2),
    "halfcheetah-medium-expert": (1158.8, 11159.0, 11261.2, 11277.9, 11353.4),
    "hopper-medium-expert": (1272.1, 2531.3, 2201.1, 2594.8, 3423.4),
    "walker2d-medium-expert": (3675.0, 5181.8, 5525.7, 5682.6, 5446.0),
}


def method_name(beta: float) -> str:
    """beta = 0 is Off2OnRL; otherwise 'UPQ b=<beta>'."""
    return "Off2OnRL" if beta == 0 else f"UPQ b={beta:g}"


def paper_value(task: str, method: str) -> float | None:
    row = TABLE1.get(task)
    return None if row is None or method not in METHODS else row[METHODS.index(method)]
