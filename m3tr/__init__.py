"""m3tr: HD map completion benchmark and model toolkit."""
