# A small maze for the stack's integration tests: the paper's maze generator with 1 m cells
# (polyhop scenario maze --cells 2x3 --cell 1.0 --seed 0): the paper's 0.4 m corridors are
# narrower than twice the hopper's measured margin (0.18 m), so they would be closed.
# Plan it with configs/services/planner-maze-small.yaml (rest grid on the cell centres).
name: maze-small
workspace: [0.0, 0.0, 3.0, 2.0]
start: [0.5, 0.5, 0.0, 0.0]
goal: [2.5, 1.5, 0.0, 0.0]
obstacles:
- [[-0.025, -0.025], [3.025, -0.025], [3.025, 0.025], [-0.025, 0.025]]
- [[-0.025, 0.975], [2.025, 0.975], [2.025, 1.025], [-0.025, 1.025]]
- [[-0.025, 1.975], [3.025, 1.975], [3.025, 2.025], [-0.025, 2.025]]
- [[-0.025, -0.025], [0.025, -0.025], [0.025, 2.025], [-0.025, 2.025]]
- [[2.975, -0.025], [3.025, -0.025], [3.025, 2.025], [2.975, 2.025]]
