"""Robot descriptions shared by the bridges and the server (numpy only)."""
