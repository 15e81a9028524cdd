"""Session format v1: writer, lazy reader, validation; importers and simulator below."""
