"""The scoring layer: metrics, the score and sweep commands, the gate, tuning and the report
(docs/scoring.md). Submodules are imported by name; this package imports none of them."""
