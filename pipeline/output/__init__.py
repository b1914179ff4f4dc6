"""The result file handeye.yaml and the HTML report."""
