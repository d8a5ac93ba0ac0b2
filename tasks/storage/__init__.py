"""The run store and what is written in it: table schemas, stage directories, and the readers of
stored stage outputs that stages, audits and benches share."""
