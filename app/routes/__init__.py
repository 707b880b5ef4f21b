"""HTTP endpoints: localize (public), maps and jobs (admin), health and metrics."""
