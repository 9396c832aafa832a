"""The paper's reported numbers (Duan et al. 2017, Tables 1-11), as data.

This is the only place the paper's numbers live. They are used to print the paper's figures
beside ours, never to compute or check a result of ours. Values are success rates in percent,
copied from Appendix A and B.6 of the paper.
"""

from __future__ import annotations

import pandas as pd

_LANDMARKS = list(range(2, 11))

#: Table 1: particle reaching, seen demonstrations and seen initial configurations.
TABLE_1 = pd.DataFrame(
    {
        "plain_lstm": [100.0, 100.0, 100.0, 100.0, 99.0, 100.0, 100.0, 100.0, 91.9],
        "lstm_attention": [100.0] * 9,
        "final_state_attention": [100.0] * 9,
    },
    index=pd.Index(_LANDMARKS, name="landmarks"),
)

#: Table 2: particle reaching, unseen demonstrations and unseen initial configurations.
TABLE_2 = pd.DataFrame(
    {
        "plain_lstm": [100.0, 100.0, 99.0, 98.0, 99.0, 98.0, 93.9, 83.8, 50.5],
        "lstm_attention": [100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 99.0, 94.9, 85.9],
        "final_state_attention": [100.0] * 9,
    },
    index=pd.Index(_LANDMARKS, name="landmarks"),
)

_STAGES_TRAIN = pd.Index(range(1, 8), name="stages")
_STAGES_TEST = pd.Index([2, 4, 5, 6, 7, 8], name="stages")
_STAGES_ALL = pd.Index(range(1, 9), name="stages")

#: Table 3: block stacking, training tasks.
TABLE_3 = pd.DataFrame(
    {
        "demo": [99.1, 95.6, 88.5, 78.6, 67.3, 55.7, 42.8],
        "dagger": [99.1, 94.3, 88.0, 78.2, 65.9, 51.5, 34.3],
        "bc": [99.1, 93.7, 86.9, 76.7, 65.4, 52.4, 37.5],
        "snapshot": [97.2, 92.6, 86.7, 76.4, 62.5, 47.0, 31.4],
        "final_state": [98.8, 86.7, 84.8, 71.9, 60.6, 43.6, 31.5],
    },
    index=_STAGES_TRAIN,
)

#: Table 4: block stacking, test tasks.
TABLE_4 = pd.DataFrame(
    {
        "demo": [95.8, 77.6, 65.9, 49.4, 46.5, 29.0],
        "dagger": [94.9, 77.0, 65.9, 50.6, 36.5, 18.0],
        "bc": [95.9, 74.8, 64.3, 46.5, 38.5, 24.0],
        "snapshot": [92.8, 77.2, 61.1, 42.6, 32.8, 19.0],
        "final_state": [94.1, 75.8, 51.9, 35.9, 32.0, 20.0],
    },
    index=_STAGES_TEST,
)

#: Table 5: DAGGER policy, all tasks, by number of ensembles.
TABLE_5 = pd.DataFrame(
    {
        1: [91.9, 92.3, 86.0, 76.6, 65.1, 49.0, 34.4, 20.0],
        2: [95.4, 92.2, 86.8, 77.4, 65.0, 50.4, 36.1, 21.0],
        5: [98.8, 94.5, 87.9, 77.9, 65.3, 50.1, 36.0, 21.0],
        10: [99.1, 94.6, 88.0, 78.0, 65.9, 51.3, 34.9, 18.0],
        20: [98.7, 94.1, 87.9, 78.3, 65.5, 50.8, 36.8, 20.0],
    },
    index=_STAGES_ALL,
).rename_axis(columns="ensembles")

#: Table 6: DAGGER policy on the 24 permutations of ``abcd``.
TABLE_6 = pd.Series(
    {
        "abcd": 83.0, "abdc": 86.0, "acbd": 92.0, "acdb": 84.0, "adbc": 91.0, "adcb": 88.0,
        "bacd": 92.0, "badc": 90.0, "bcad": 92.0, "bcda": 88.0, "bdac": 94.0, "bdca": 88.0,
        "cabd": 82.0, "cadb": 87.0, "cbad": 95.0, "cbda": 87.0, "cdab": 91.0, "cdba": 93.0,
        "dabc": 90.0, "dacb": 92.0, "dbac": 88.0, "dbca": 90.0, "dcab": 91.0, "dcba": 84.0,
    },
    name="success",
).rename_axis("task")


def _breakdown(rows: list[list[float]]) -> pd.DataFrame:
    return pd.DataFrame(
        rows,
        columns=["success", "recoverable failure", "manipulation failure", "wrong move"],
        index=_STAGES_ALL,
    )


#: Tables 7-11: breakdown of success and failure scenarios (percent of episodes).
TABLE_7 = _breakdown([  # Demo policy
    [99.3, 0.0, 0.7, 0.0], [95.9, 0.4, 3.7, 0.0], [89.1, 0.7, 10.1, 0.1],
    [79.2, 1.2, 19.4, 0.1], [67.5, 1.4, 30.9, 0.2], [55.2, 1.4, 43.1, 0.3],
    [44.6, 1.7, 53.2, 0.6], [30.9, 4.3, 64.9, 0.0],
])
TABLE_8 = _breakdown([  # DAGGER
    [99.4, 0.0, 0.6, 0.0], [95.3, 0.9, 3.8, 0.0], [89.1, 1.9, 8.8, 0.1],
    [79.5, 3.5, 16.7, 0.3], [69.1, 5.0, 25.6, 0.3], [55.8, 7.3, 36.4, 0.5],
    [39.0, 8.6, 51.5, 0.8], [21.2, 14.1, 62.4, 2.4],
])
TABLE_9 = _breakdown([  # BC
    [99.6, 0.0, 0.4, 0.0], [95.6, 1.1, 3.2, 0.1], [88.1, 2.2, 9.5, 0.2],
    [78.5, 4.5, 16.8, 0.2], [67.2, 6.6, 25.7, 0.4], [53.9, 8.3, 37.1, 0.6],
    [40.6, 9.8, 48.7, 0.9], [27.0, 13.5, 58.4, 1.1],
])
TABLE_10 = _breakdown([  # Snapshot
    [99.1, 0.0, 0.9, 0.0], [94.5, 1.6, 3.8, 0.1], [88.0, 2.5, 9.3, 0.2],
    [78.9, 4.6, 16.2, 0.3], [65.6, 8.0, 25.8, 0.6], [50.8, 8.3, 40.2, 0.7],
    [36.1, 9.2, 54.2, 0.4], [21.6, 11.4, 65.9, 1.1],
])
TABLE_11 = _breakdown([  # Final state
    [99.2, 0.0, 0.8, 0.0], [95.1, 1.3, 3.6, 0.0], [86.7, 2.5, 9.7, 1.1],
    [75.2, 4.0, 18.3, 2.5], [60.5, 4.3, 31.2, 4.0], [45.5, 4.7, 45.5, 4.3],
    [34.9, 5.6, 57.3, 2.2], [24.1, 3.6, 72.3, 0.0],
])

#: Which policy each failure-breakdown table describes.
BREAKDOWN_TABLES = {
    "demo": TABLE_7, "dagger": TABLE_8, "bc": TABLE_9, "snapshot": TABLE_10,
    "final_state": TABLE_11,
}

TABLES = {
    1: TABLE_1, 2: TABLE_2, 3: TABLE_3, 4: TABLE_4, 5: TABLE_5, 6: TABLE_6, 7: TABLE_7,
    8: TABLE_8, 9: TABLE_9, 10: TABLE_10, 11: TABLE_11,
}


def table(number: int):
    """The paper's Table ``number`` (1-11) as a pandas object (a copy)."""
    if number not in TABLES:
        raise ValueError(f"the paper has Tables 1-11; there is no Table {number}")
    return TABLES[number].copy()
