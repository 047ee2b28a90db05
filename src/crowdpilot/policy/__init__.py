"""The policy: action bins and soft labels, the shared backbone with meta and task heads, export."""
