"""The run store and what is written in it: the table schemas (declared once, `schemas`), stage
directories and their files, the nightly ledger, and the readers of stored stage outputs that
stages, audits and benches share (`stage_outputs`, `network_tables`, `covariance_table`)."""
