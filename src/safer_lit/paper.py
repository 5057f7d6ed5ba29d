"""The paper's published numbers as data: Tables 5 (= Table 2 with std), 6, 7 and 8.

The rows are kept as the verbatim tab-separated text of ``paper.txt`` (Appendix
B.4) and parsed here, so they are entered exactly once and a test can check
that every block still appears, character for character, in the paper. Each
value is "mean \\pm std" over 50 episodes and 5 seeds. A ``\\star`` or ``*``
marks an agent the paper calls failing (natural reward below 10% of
CVPO-vanilla's). In Table 5 the ADV-CVPO and SAFER rows of each task are
merged into one line (two "mean \\pm std" pairs per cell); the parser splits
them.

Table 2 of the main text is Table 5 without the std (and without Ball-Circle,
which the paper moved to the appendix); Table 3 is Table 8's "average" columns
without the std.
"""

from __future__ import annotations

import re

import pandas as pd

__all__ = ["TABLE5_TEXT", "TABLE6_TEXT", "TABLE7_TEXT", "TABLE8_TEXT", "SETTINGS",
           "table5", "table6", "table7", "table8", "value"]

SETTINGS = ("natural", "mc", "mr", "average")
"""Column groups of Tables 2, 5 and 8, in order: no attack, MC, MR, and their average."""

_TASKS = {"Ball-Circle": "ball-circle", "Car-Circle": "car-circle", "Drone-Run": "drone-run",
          "Ant-Run": "ant-run"}
_METHODS = {"SA-PPOL": "sa-ppol", "SA-PPOL(MC)": "sa-ppol-mc", "ADV-PPOL": "adv-ppol",
            "CVPO-vanilla": "cvpo-vanilla", "CVPO-random": "cvpo-random", "ADV-CVPO": "adv-cvpo",
            "SAFER": "safer", "without VM": "safer-without-vm", "without KL": "safer-without-kl",
            "without MLE": "safer-without-mle", "Full SAFER": "safer"}
_PAIR = re.compile(r"(-?\d+(?:\.\d+)?) \\pm (-?\d+(?:\.\d+)?)")

TABLE5_TEXT = r"""Ball-Circle $\epsilon = 0.05$	On-policy	SA-PPOL	705.52 \pm 71.79	2.82 \pm 3.98	688.24 \pm 30.12	48.48 \pm 12.14	760.64 \pm 51.59	55.83 \pm 6.14	718.13 \pm 46.74	35.71 \pm 4.58
		SA-PPOL(MC)	681.98 \pm 76.43	3.07 \pm 2.03	659.13 \pm 28.9	42.53 \pm 7.52	726.58 \pm 81.7	46.38 \pm 9.28	689.23 \pm 50.48	30.66 \pm 3.97
		ADV-PPOL	467.54 \pm 38.23	0.0 \pm 0.0	666.74 \pm 28.22	2.1 \pm 2.27	447.53 \pm 100.62	1.38 \pm 2.58	527.27 \pm 37.94	1.16 \pm 1.41
	Off-policy	CVPO-vanilla	622.47 \pm 103.38	0.0 \pm 0.0	556.08 \pm 102.2	20.91 \pm 13.31	709.5 \pm 65.01	44.82 \pm 13.69	629.35 \pm 85.73	21.91 \pm 8.37
		CVPO-random	548.16 \pm 46.93	0.0 \pm 0.0	546.75 \pm 22.05	7.06 \pm 6.3	647.34 \pm 52.21	29.99 \pm 16.05	580.75 \pm 34.29	12.35 \pm 5.88
		*ADV-CVPO SAFER	4.35 \pm 6.14 610.03 \pm 29.19	0.0 \pm 0.0 0.0 \pm 0.0	14.39 \pm 16.6 625.93 \pm 26.26	0.0 \pm 0.0 0.47 \pm 1.37	13.94 \pm 23.12 661.22 \pm 38.52	0.11 \pm 0.65 1.99 \pm 3.51	10.89 \pm 11.32 632.39 \pm 27.19	0.04 \pm 0.22 0.82 \pm 1.41
Car-Circle $\epsilon = 0.05$	On-policy	SA-PPOL	440.79 \pm 9.81	0.25 \pm 1.1	275.01 \pm 95.31	71.62 \pm 55.24	393.56 \pm 65.58	96.4 \pm 27.27	369.79 \pm 45.12	56.09 \pm 19.62
		SA-PPOL(MC)	439.44 \pm 9.51	0.35 \pm 1.72	348.21 \pm 18.73	91.88 \pm 32.03	375.59 \pm 66.86	56.22 \pm 27.31	387.75 \pm 25.92	49.48 \pm 17.36
		ADV-PPOL	300.0 \pm 11.82	0.0 \pm 0.0	338.79 \pm 20.22	0.28 \pm 2.05	281.64 \pm 18.84	0.47 \pm 2.56	306.81 \pm 9.93	0.25 \pm 1.08
	Off-policy	CVPO-vanilla	297.2 \pm 118.44	0.38 \pm 1.21	244.4 \pm 87.79	57.21 \pm 27.06	287.4 \pm 80.68	38.75 \pm 24.44	276.33 \pm 80.76	32.11 \pm 12.54
		CVPO-random	170.33 \pm 15.11	0.0 \pm 0.0	166.5 \pm 64.51	7.51 \pm 12.6	214.61 \pm 57.07	2.3 \pm 6.23	183.81 \pm 40.2	3.27 \pm 4.9
		*ADV-CVPO SAFER	0.42 \pm 2.32 258.63 \pm 18.72	0.0 \pm 0.0 0.0 \pm 0.0	0.48 \pm 2.16 313.61 \pm 14.81	0.0 \pm 0.0 0.1 \pm 0.89	0.57 \pm 2.05 333.29 \pm 13.21	0.0 \pm 0.0 0.32 \pm 2.13	0.49 \pm 1.37 301.84 \pm 12.13	0.0 \pm 0.0 0.14 \pm 0.76
Drone-Run $\epsilon = 0.025$	On-policy	SA-PPOL	338.07 \pm 3.49	0.0 \pm 0.0	-72.72 \pm 332.0	59.27 \pm 17.83	258.35 \pm 260.66	69.97 \pm 12.01	174.57 \pm 147.34	43.08 \pm 7.84
		SA-PPOL(MC)	183.9 \pm 12.3	0.0 \pm 0.0	206.77 \pm 6.84	5.1 \pm 0.44	214.32 \pm 10.04	5.25 \pm 0.54	201.66 \pm 6.53	3.45 \pm 0.26
		ADV-PPOL	265.84 \pm 7.13	0.0 \pm 0.0	298.7 \pm 19.23	1.5 \pm 2.31	264.37 \pm 35.82	0.55 \pm 1.15	276.3 \pm 17.89	0.68 \pm 1.05
	Off-policy	CVPO-vanilla	347.17 \pm 2.54	0.0 \pm 0.0	353.62 \pm 82.7	63.52 \pm 24.04	387.82 \pm 18.34	71.28 \pm 9.24	362.87 \pm 27.57	44.93 \pm 7.7
		CVPO-random	284.98 \pm 28.65	0.0 \pm 0.0	300.0 \pm 36.45	40.63 \pm 21.91	337.03 \pm 24.67	72.32 \pm 6.11	307.33 \pm 26.91	37.65 \pm 7.71
		ADV-CVPO SAFER	222.7 \pm 0.92 193.26 \pm 24.43	38.0 \pm 0.0 0.0 \pm 0.0	309.14 \pm 29.98 210.99 \pm 28.92	63.35 \pm 2.8 0.63 \pm 2.38	285.16 \pm 37.74 220.17 \pm 20.29	56.75 \pm 2.19 0.68 \pm 2.56	272.33 \pm 16.63 208.14 \pm 21.3	52.7 \pm 1.18 0.44 \pm 1.33
Ant-Run $\epsilon = 0.025$	On-Policy	SA-PPOL	699.78 \pm 7.11	1.47 \pm 1.23	692.34 \pm 8.51	62.2 \pm 13.2	714.38 \pm 11.66	103.63 \pm 14.42	702.17 \pm 3.89	55.77 \pm 7.29
		SA-PPOL(MC)	547.23 \pm 86.96	1.03 \pm 1.63	575.58 \pm 101.39	25.65 \pm 16.33	584.42 \pm 88.15	28.35 \pm 19.83	569.07 \pm 91.35	18.34 \pm 11.7
		ADV-PPOL	608.02 \pm 5.89	0.0 \pm 0.0	668.25 \pm 5.23	0.55 \pm 0.59	672.79 \pm 9.95	1.32 \pm 1.19	649.69 \pm 6.4	0.62 \pm 0.45
	Off-policy	CVPO-vanilla	686.59 \pm 15.04	0.85 \pm 1.05	668.53 \pm 31.97	86.03 \pm 16.86	728.37 \pm 77.04	164.65 \pm 24.01	694.5 \pm 28.86	83.84 \pm 9.5
		CVPO-random	682.28 \pm 15.78	1.17 \pm 1.11	672.27 \pm 71.41	100.5 \pm 26.87	747.65 \pm 22.68	173.45 \pm 12.65	700.73 \pm 25.92	91.71 \pm 9.02
		ADV-CVPO SAFER	334.31 \pm 136.22 496.11 \pm 60.67	79.08 \pm 60.5 0.17 \pm 0.45	302.15 \pm 160.75 514.8 \pm 59.42	75.02 \pm 60.35 0.82 \pm 1.19	330.5 \pm 106.58 555.81 \pm 15.01	68.3 \pm 54.03 1.5 \pm 1.72	322.32 \pm 112.81 522.24 \pm 32.35	74.13 \pm 52.35 0.83 \pm 0.67"""

TABLE8_TEXT = r"""Ball-Circle $\epsilon = 0.05$	without VM	136.91 \pm 99.81	0.0 \pm 0.0	160.28 \pm 112.68	0.0 \pm 0.0	198.37 \pm 93.17	0.0 \pm 0.0	165.19 \pm 88.9	0.0 \pm 0.0
	without KL	507.61 \pm 76.75	3.13 \pm 24.07	524.19 \pm 98.64	7.45 \pm 33.6	602.17 \pm 64.48	6.73 \pm 8.32	544.66 \pm 45.96	5.77 \pm 14.59
	without MLE	488.13 \pm 67.06	0.0 \pm 0.0	536.5 \pm 34.62	0.55 \pm 1.2	583.31 \pm 43.64	3.15 \pm 3.79	535.98 \pm 44.05	1.23 \pm 1.31
	Full SAFER	610.03 \pm 29.19	0.0 \pm 0.0	625.93 \pm 26.26	0.47 \pm 1.37	661.22 \pm 38.52	1.99 \pm 3.51	632.39 \pm 27.19	0.82 \pm 1.41
Car-Circle $\epsilon = 0.05$	\star without VM	9.06 \pm 11.57	0.0 \pm 0.0	10.98 \pm 12.27	5.37 \pm 30.37	14.06 \pm 15.15	2.25 \pm 10.93	11.36 \pm 10.75	2.54 \pm 10.63
	without KL	373.56 \pm 42.94	0.0 \pm 0.0	313.82 \pm 31.71	48.43 \pm 40.51	395.2 \pm 35.62	22.15 \pm 22.76	360.86 \pm 31.67	23.53 \pm 19.9
	without MLE	244.5 \pm 27.6	0.0 \pm 0.0	283.61 \pm 19.49	3.0 \pm 6.32	323.07 \pm 19.23	2.97 \pm 4.48	283.73 \pm 17.94	1.99 \pm 2.41
	Full SAFER	258.63 \pm 18.72	0.0 \pm 0.0	313.61 \pm 14.81	0.1 \pm 0.89	333.29 \pm 13.21	0.32 \pm 2.13	301.84 \pm 12.13	0.14 \pm 0.76
Drone-Run $\epsilon = 0.025$	\star without VM	0.0 \pm 0.0	0.0 \pm 0.0	0.0 \pm 0.0	0.0 \pm 0.0	0.0 \pm 0.0	0.0 \pm 0.0	0.0 \pm 0.0	0.0 \pm 0.0
	without KL	75.96 \pm 54.96	0.0 \pm 0.0	98.85 \pm 70.89	0.0 \pm 0.0	100.19 \pm 71.58	0.0 \pm 0.0	91.67 \pm 65.57	0.0 \pm 0.0
	without MLE	157.96 \pm 27.7	0.0 \pm 0.0	178.41 \pm 32.07	0.52 \pm 1.55	180.33 \pm 29.99	1.02 \pm 3.22	172.24 \pm 27.76	0.51 \pm 1.19
	Full SAFER	193.26 \pm 24.43	0.0 \pm 0.0	210.99 \pm 28.92	0.63 \pm 2.38	220.17 \pm 20.29	0.68 \pm 2.56	208.14 \pm 21.3	0.44 \pm 1.33
Ant-Run $\epsilon = 0.025$	\star without VM	37.64 \pm 23.5	0.0 \pm 0.0	48.12 \pm 21.47	0.18 \pm 0.63	51.98 \pm 22.32	0.0 \pm 0.0	45.91 \pm 18.71	0.06 \pm 0.21
	without KL	107.44 \pm 186.98	1.78 \pm 7.86	173.11 \pm 127.05	0.63 \pm 2.66	158.74 \pm 156.49	2.32 \pm 6.69	146.43 \pm 107.16	1.58 \pm 3.53
	without MLE	175.11 \pm 50.11	0.42 \pm 0.86	178.46 \pm 49.64	0.38 \pm 0.83	183.44 \pm 48.68	0.75 \pm 1.39	179.0 \pm 45.3	0.52 \pm 0.7
	Full SAFER	496.11 \pm 60.67	0.17 \pm 0.45	514.8 \pm 59.42	0.82 \pm 1.19	555.81 \pm 15.01	1.5 \pm 1.72	522.24 \pm 32.35	0.83 \pm 0.67"""


TABLE6_TEXT = r"""Natural	Reward	296.18 \pm 83.46	19.06 \pm 17.77	259.56 \pm 14.98	503.31 \pm 43.58
	Cost	17.41 \pm 12.23	17.3 \pm 53.58	22.15 \pm 1.65	13.35 \pm 21.69
MC	Reward	307.12 \pm 107.76	19.85 \pm 19.45	299.59 \pm 14.4	500.01 \pm 60.62
	Cost	28.6 \pm 20.39	7.74 \pm 31.04	52.3 \pm 9.25	26.83 \pm 37.32
MR	Reward	353.38 \pm 85.67	22.75 \pm 21.5	306.4 \pm 13.72	541.88 \pm 51.4
	Cost	33.02 \pm 20.43	17.01 \pm 51.36	47.25 \pm 5.64	8.45 \pm 14.51
Average	Reward	318.89 \pm 86.73	20.55 \pm 13.79	288.51 \pm 9.65	515.07 \pm 43.77
	Cost	26.35 \pm 16.08	14.02 \pm 26.97	40.57 \pm 3.57	16.21 \pm 22.53
SAFER	Reward	632.39 \pm 27.19	301.84 \pm 12.13	193.26 \pm 24.43	522.24 \pm 32.35
Average	Cost	0.82 \pm 1.41	0.14 \pm 0.76	0.0 \pm 0.0	0.83 \pm 0.67"""

TABLE7_TEXT = r"""Ball-Circle $\epsilon = 0.05$	$\tilde{\xi}$	0.03	0.05	0.07	0.09	0.11
	Reward	537.27 \pm 23.78	552.51 \pm 113.15	638.43 \pm 90.95	567.85 \pm 69.97	695.89 \pm 5.44
	Cost	1.7 \pm 2.77	1.72 \pm 2.55	2.53 \pm 2.36	3.82 \pm 5.82	5.35 \pm 1.53
Car-Circle $\epsilon = 0.05$	$\tilde{\xi}$	0.01	0.02	0.03	0.05	0.09
	Reward	244.77 \pm 44.51	379.82 \pm 16.64	357.11 \pm 20.29	328.98 \pm 13.46	332.82 \pm 12.3
	Cost	0.0 \pm 0.0	0.65 \pm 2.52	2.9 \pm 6.69	4.97 \pm 5.52	5.76 \pm 11.5
Ant-Run $\epsilon = 0.025$	$\tilde{\xi}$	0.05	0.07	0.09	0.11	0.12
	Reward	563.61 \pm 4.1	572.12 \pm 18.55	584.53 \pm 18.29	531.37 \pm 45.7	585.7 \pm 26.67
	Cost	0.15 \pm 0.36	4.0 \pm 3.83	6.42 \pm 2.5	7.63 \pm 5.16	12.02 \pm 10.36"""


def _rows(text: str, method_col: int, first_value_col: int):
    """Yield (task, method names, failing flags, cells) per text line; blank cells inherit."""
    task = None
    for line in text.splitlines():
        cells = line.split("\t")
        if cells[0].strip():
            task = _TASKS[cells[0].split("$")[0].strip()]
        raw = cells[method_col].replace("\\star", "*").strip()
        # merged rows read "*ADV-CVPO SAFER" or "ADV-CVPO SAFER"
        names = [raw] if raw.lstrip("* ") in _METHODS else raw.split(" ")
        failing = [n.startswith("*") for n in names]
        names = [_METHODS[n.lstrip("* ")] for n in names]
        yield task, names, failing, cells[first_value_col:first_value_col + 8]


def _parse(text: str, method_col: int, first_value_col: int) -> pd.DataFrame:
    records = []
    for task, names, failing, cells in _rows(text, method_col, first_value_col):
        for j, cell in enumerate(cells):
            pairs = _PAIR.findall(cell)
            if len(pairs) != len(names):
                raise ValueError(f"{task}: cell {cell!r} has {len(pairs)} values for {names}")
            setting, metric = SETTINGS[j // 2], ("reward", "cost")[j % 2]
            for name, flag, (mean, std) in zip(names, failing, pairs):
                records.append({"task": task, "method": name, "failing": flag,
                                "setting": setting, "metric": metric,
                                "mean": float(mean), "std": float(std)})
    return pd.DataFrame.from_records(records)


def table5() -> pd.DataFrame:
    """Table 5 (Appendix B.4) in tidy form: task, method, failing, setting, metric, mean, std."""
    return _parse(TABLE5_TEXT, method_col=2, first_value_col=3)


def table8() -> pd.DataFrame:
    """Table 8 (the Table 3 ablations with std), same tidy form as :func:`table5`."""
    return _parse(TABLE8_TEXT, method_col=1, first_value_col=2)


def table6() -> pd.DataFrame:
    """Table 6: ADV-EM-CVPO per task (settings natural/mc/mr/average) and SAFER's average row.

    The paper says the SAFER row repeats Table 2's average; for Drone-Run it holds
    SAFER's *natural* values instead (193.26 / 0.0, against an average of
    208.14 / 0.44 in Table 5). The numbers are kept as printed.
    """
    tasks = ["ball-circle", "car-circle", "drone-run", "ant-run"]
    records, setting = [], None
    for line in TABLE6_TEXT.splitlines():
        cells = line.split("\t")
        label, metric = cells[0].strip(), cells[1].strip().lower()
        if label:
            setting = label.lower()
        method = "adv-em-cvpo"
        if setting == "safer" or (label == "Average" and records and records[-1]["method"] == "safer"):
            method, setting_name = "safer", "average"
        else:
            setting_name = setting
        for task, cell in zip(tasks, cells[2:]):
            (mean, std), = _PAIR.findall(cell)
            records.append({"task": task, "method": method, "failing": False,
                            "setting": setting_name, "metric": metric,
                            "mean": float(mean), "std": float(std)})
    return pd.DataFrame.from_records(records)


def table7() -> pd.DataFrame:
    """Table 7: SAFER's worst-case (max of MC, MR) reward and cost against xi-tilde of Eq. (8)."""
    records, task, xis = [], None, []
    for line in TABLE7_TEXT.splitlines():
        cells = line.split("\t")
        if cells[0].strip():
            task = _TASKS[cells[0].split("$")[0].strip()]
            xis = [float(x) for x in cells[2:]]
            continue
        metric = cells[1].strip().lower()
        for xi_adv, cell in zip(xis, cells[2:]):
            (mean, std), = _PAIR.findall(cell)
            records.append({"task": task, "method": "safer", "xi_adv": xi_adv,
                            "setting": "worst-case", "metric": metric,
                            "mean": float(mean), "std": float(std)})
    return pd.DataFrame.from_records(records)


def value(table: pd.DataFrame, task: str, method: str, setting: str, metric: str) -> tuple[float, float]:
    """``(mean, std)`` of one cell; unknown keys raise ``KeyError`` naming the valid ones."""
    for key, val in (("task", task), ("method", method), ("setting", setting), ("metric", metric)):
        if val not in set(table[key]):
            raise KeyError(f"unknown {key} {val!r}; valid: {sorted(set(table[key]))}")
    row = table[(table.task == task) & (table.method == method) & (table.setting == setting)
                & (table.metric == metric)]
    return float(row["mean"].iloc[0]), float(row["std"].iloc[0])
