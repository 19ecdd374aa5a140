"""The console scripts (lb-*): argument parsing, output, exit codes. Nothing imports them."""
