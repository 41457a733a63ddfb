"""The top floor: the `flywheel` command and the cluster.

Owns: the CLI (`deploy.cli`, one entry point, each subcommand implemented in its own package), the
process supervisor (`deploy.supervisor`: start, restart with backoff, ordered stop, status; knows
nothing of Flywheel), `flywheel up` (`deploy.up`: the Flywheel plan on top of it), `flywheel certs` (`deploy.certs`: the
cluster CA and role certificates), the Rerun hub, and
the benchmarks that combine several services.
May import: everything. Must never be imported by `wire` or any service package.
"""
