"""The ALOHA bridge's drivers backed by the SAPIEN workcell (see rehearsal/README.md)."""
