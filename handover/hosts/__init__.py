"""Hosts and links between them: network namespaces, the link relays and the secured router."""
