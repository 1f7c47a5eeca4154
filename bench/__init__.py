"""cloudstudio.bench: benchmark suites (speed against error), JSON reports in bench/results/.

Importing the package notes the load average once (``bench.machine_record.START_LOAD``): the
`cloudstudio bench ...` command imports it before a suite starts, so every JSON can say what the
load was before its run and after it (``with_machine``)."""

from cloudstudio.bench import machine_record as _machine_record  # noqa: F401  (notes START_LOAD)
