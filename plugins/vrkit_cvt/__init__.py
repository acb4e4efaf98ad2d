"""vrkit plugin (under construction)."""
