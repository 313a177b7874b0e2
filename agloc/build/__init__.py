"""Running the build: see README.md beside this file (the data flow of agloc is docs/architecture.md)."""
