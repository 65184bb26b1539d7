"""Transport frontends: each turns its messages into intake calls and reply_to objects."""
