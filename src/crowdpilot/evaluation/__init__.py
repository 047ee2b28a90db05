"""The paper's evaluation protocol, the navigation metrics and the report."""
