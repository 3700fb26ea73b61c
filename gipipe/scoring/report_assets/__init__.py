"""The report page's HTML, JavaScript and CSS (package data; `gipipe.scoring.report` copies
them)."""
