"""The commands people run: the CLI, dvf up, the demo, reports and the deployment tools."""
