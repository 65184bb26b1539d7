"""ViperX / WidowX arms over Dynamixel Protocol 2.0."""
