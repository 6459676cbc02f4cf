# Planner config for the small test hall (tests/data/plan_small_hall.yaml, 30 x 14 m): the reduced candidate set
# of the planner tests (tests/helpers.py small_plan_config), the indoor experiment's robots and error sources.
# The scene on which `--min-redundancy 0.2` was measured through plan -> run -> solve (min r 0.210).
# Plan: cpsgraph plan tests/data/plan_small_hall.yaml --out runs/plan_small_hall --config experiments/plan_small_hall.yaml
name: small
like_experiment: indoor_hall.yaml
start: {xy_m: [0.0, 0.0]}
scanner: {decimation: 4}
objective: {max_leg_m: 12.0, narrow_clearance_m: 2.0, min_child_range_m: 6.0, max_stations: 6, front_points: 4, select_by: white}
