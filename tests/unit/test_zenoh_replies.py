"""A process answering a query of its own session must never wait on itself.

In a `fleet host` one loop both asks (a robot's formation query) and answers (the other
robots' queryables, in the same session); zenoh delivers such a reply on the answering thread.
With a bounded FifoChannel as the asker's handler, the 257th reply blocked that thread until
someone drained the channel: the thread itself. 100 robots in hosts of 10 hung like this in
about one start in six.
"""

import threading

import zenoh
from local_zenoh import local_router

from fleet.runtime.zenoh_session import get_all

REPLIES = 1000  # well past the default channel's 256


def test_one_thread_asks_and_answers_a_thousand_replies() -> None:
    with local_router() as session:
        queryable = session.declare_queryable("t/formation/*", zenoh.handlers.RingChannel(4))
        answered: list[int] = []

        def ask_and_answer() -> None:
            replies = get_all(session, "t/formation/*", 10.0)
            query = queryable.recv()
            with query:
                for n in range(REPLIES):
                    query.reply("t/formation/1", str(n).encode())
            answered.extend(int(r.ok.payload.to_bytes()) for r in replies.wait(10.0) if r.ok is not None)

        thread = threading.Thread(target=ask_and_answer, daemon=True)
        thread.start()
        thread.join(20.0)
        assert not thread.is_alive(), "replying to a query of one's own session blocked"
        assert answered == list(range(REPLIES))
        queryable.undeclare()
