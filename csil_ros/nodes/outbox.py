"""
Messages held until their topic has a reader.

A VOLATILE message published before any subscriber matched is lost: a policy node whose first
transitions are ready before discovery found the replay node (seen with a short pretraining)
holds them and sends them in order once a reader matched.
"""

from collections import deque


class Outbox:
    """Items for one publisher, converted to messages when they go out; at most `limit` held."""

    def __init__(self, publisher, convert, limit: int):
        """Hold items for `publisher`; convert(item) returns the message to publish."""
        self.publisher, self.convert, self.limit = publisher, convert, limit
        self.held = deque()
        self.dropped = 0  # oldest items dropped while nobody read the topic

    def send(self, items):
        """Queue `items` and publish everything held if the topic has a subscriber."""
        self.held.extend(items)
        if self.held and self.publisher.get_subscription_count() == 0:
            while len(self.held) > self.limit:
                self.held.popleft()
                self.dropped += 1
            return
        while self.held:
            self.publisher.publish(self.convert(self.held.popleft()))
