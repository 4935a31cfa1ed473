# polyhop service record: every message of polyhop/<robot>/** to <run-dir>/bus.mcap (MCAP,
# the raw wire bytes; docs/deploy.md "Recording the bus"). Off unless `polyhop up --record-bus`.
rate_hz: 20.0                 # how often the queue is written to the file
file: bus.mcap                # in the run directory (a restarted recorder writes bus.1.mcap)
key_expr: "**"                # what is recorded, below polyhop/<robot>/
chunk_bytes: 262144           # MCAP chunk (compression unit; what a killed recorder loses at most)
compression: zstd             # zstd | lz4 | none
max_queue: 200000             # messages waiting for the file; beyond, new ones are dropped (counted)
