"""The paper's published figures, for the study reports to print beside ours.

Sources (../paper/lago_policy.tex): Table I "Real-World Evaluation" (Q2: DP against LAGO with
the planner off, 20 rollouts per task) and Table II "Success rate on four real-world manipulation
tasks" (Q3). Q1 (Fig. 6) is published as a plot only, so only its qualitative claim is quoted.
The paper's tasks are real-world ones; ours are their simulated namesakes (pick_place,
peg_insertion for pen insertion, cup_transfer, box_organizing), so numbers compare in trend only.
"""

from __future__ import annotations

#: Table I: task -> method -> (SR, ATR s, CON, ISJ)
TABLE_I: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "pick_place": {"dp": (0.85, 16.91, 0.034, 27.29), "lago": (1.0, 15.41, 0.019, 24.37)},
    "peg_insertion": {"dp": (0.70, 8.76, 0.0092, 32.71), "lago": (0.90, 7.94, 0.011, 21.45)},  # "Pen Insertion"
    "cup_transfer": {"dp": (0.10, 10.27, 0.041, 26.34), "lago": (0.40, 10.62, 0.0083, 10.11)},
    "box_organizing": {"dp": (0.60, 28.13, 0.072, 96.10), "lago": (0.85, 27.31, 0.026, 29.07)},
}

#: §IV-C ablation on Box Organizing without the trajectory optimization (refiner)
NO_REFINER_BOX = {"con": 0.041, "isj": 40.03}

#: Table II: task -> planner variant -> SR. Paper columns: Box, Cup, Pouring, Pen.
TABLE_II: dict[str, dict[str, float]] = {
    "box_organizing": {"none": 0.40, "local": 0.60, "goal": 1.0},
    "cup_transfer": {"none": 0.0, "local": 0.20, "goal": 0.80},
    "peg_insertion": {"none": 0.60, "local": 0.80, "goal": 1.0},  # "Pen"
}

Q1_CLAIM = (
    "Fig. 6 (plot only): as the future-action shift grows from 0 to 4 steps, SAIL and CFG lose "
    "SR and gain CON monotonically; LA-CFG stays markedly more stable (higher SR, smaller CON change)."
)

LONG_RANGE_CLAIM = (
    "§IV-E (figure only): a policy trained on keyboard demonstrations reproduces their axis-aligned, "
    "piecewise motion; goal-directed planning replaces it with a direct path to the predicted goal and "
    "substantially reduces completion time. No number is published."
)
