"""Session reports and patient progress for the therapist (docs/reports.md)."""
