"""Feature extraction from laser scans and sonar returns."""
