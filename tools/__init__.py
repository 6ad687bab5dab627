"""Developer tools outside the shipped packages: report generation and the load tester."""
