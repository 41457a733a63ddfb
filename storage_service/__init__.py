"""The NeverEnding Storage: makes every episode durable and answers questions about the store.

Owns: the storage service (validate, assemble, write one MCAP file, commit its row, acknowledge), the
metadata store (SQLite / PostgreSQL, schema and migrations), read-only SQL, tags, the training batch
sampler and server, the Python read API. docs/STORAGE.md, docs/NES.md.
May import: `wire` (and the cage, only in its ingest benchmark). Never `deploy`.
Imported by: the experiment drivers (the sampler, the metadata store), `flywheel reward-metrics`
(`reward_service.report`, the local reader) and `deploy`; everyone else reaches the store over the
bus (`wire.nes`, `wire.batches`).
"""
