# Small forest for the stack's integration tests and `make demo`: 3.5 x 2.5 m, a 2.5 m
# crossing that the central block forces around, at the hopper's measured limits
# (configs/robots/archer.yaml: vmax 0.4 m/s, margin 0.12 m = body radius + tube); gaps between
# inflated obstacles are >= 0.3 m.
name: forest-small
workspace: [0.0, 0.0, 3.5, 2.5]
start: [0.5, 1.25, 0.0, 0.0]
goal: [3.0, 1.25, 0.0, 0.0]
obstacles:
- [[1.55, 1.05], [1.95, 1.05], [1.95, 1.45], [1.55, 1.45]]
- [[0.9, 0.2], [1.3, 0.25], [1.1, 0.55]]
- [[2.45, 2.0], [2.75, 1.95], [2.9, 2.15], [2.7, 2.35], [2.45, 2.25]]
- [[2.55, 0.2], [2.9, 0.2], [2.9, 0.5], [2.55, 0.5]]
- [[0.85, 1.95], [1.05, 1.85], [1.25, 1.95], [1.25, 2.15], [1.05, 2.25], [0.85, 2.15]]
