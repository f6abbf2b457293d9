"""What observes a run: the Sink base, the verdict, the recorder, telemetry, progress."""
