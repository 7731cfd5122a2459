"""KMZ52 data-sheet figures as the application note AN00022 quotes them (Table 1, §5.1, §5.5.7).

Nominal values only: a procedure that needs a board's real figure measures it.
"""

SENSITIVITY_MV_PER_V_PER_KA_PER_M = 16.0  # Table 1, typical
OFFSET_LIMIT_MV_PER_V = 1.5  # Table 1, +/-
OFFSET_DRIFT_LIMIT_UV_PER_V_PER_K = 3.0  # §5.1, +/-
SENSITIVITY_TEMPCO_PCT_PER_K = -0.31  # §5.5.7
COIL_TEMPCO_PCT_PER_K = 0.01  # §5.5.7
APPLICABLE_RANGE_A_PER_M = 200.0  # Table 1: +/-0.2 kA/m
NON_ORTHOGONALITY_LIMIT_DEG = 2.0  # §5.1
