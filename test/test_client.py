"""graph.Client: an unanswered service request is re-sent on the same client.

A new rclpy client per resend gave the server a new response reader to match at every
attempt, and rmw_fastrtps drops a response whose reader the server has not matched soon
after the request: on a loaded host every attempt could be lost (test_shutdown once saw
get_parameters unanswered for 60 s). Here a server leaves its first request unanswered.
"""

import threading

import rclpy
from rcl_interfaces.srv import GetParameters
from rclpy.context import Context
from rclpy.task import Future

from piezo_flapper_ros.runner import graph
from piezo_flapper_ros.ros.node_runner import make_executor


def test_unanswered_request_is_sent_again_on_the_same_client(monkeypatch):
    # Re-sent after 0.5 s instead of 5 s: the behaviour, not the delay, is tested.
    monkeypatch.setattr(graph, 'RESEND_AFTER_S', 0.5)
    ctx = Context()
    rclpy.init(context=ctx)
    server = rclpy.create_node('drops_first', context=ctx)
    seen = []
    never = Future()

    async def on_request(request, response):
        seen.append(list(request.names))
        if len(seen) == 1:
            await never         # the first request is never answered
        return response

    server.create_service(GetParameters, '/drops_first/probe', on_request)
    executor = make_executor(ctx)
    executor.add_node(server)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    client = graph.Client('client_probe')
    created = []
    create = client.node.create_client
    client.node.create_client = lambda *a, **k: created.append(a) or create(*a, **k)
    try:
        res = client.call(GetParameters, '/drops_first/probe',
                          GetParameters.Request(names=['a']), 60.0)
        first = client._clients[(GetParameters, '/drops_first/probe')]
        assert res is not None and seen == [['a'], ['a']]
        # One rclpy client for the service, made once, kept for the next call, nothing
        # pending on it (the re-sent-on-a-new-client version made two).
        assert len(created) == 1 and list(client.node.clients) == [first]
        assert client.call(GetParameters, '/drops_first/probe',
                           GetParameters.Request(names=['b']), 60.0) is not None
        assert len(created) == 1 and list(client.node.clients) == [first]
        assert seen[-1] == ['b']
        assert not first._pending_requests
    finally:
        client.close()
        executor.shutdown(timeout_sec=5.0)
        thread.join(5.0)
        server.destroy_node()
        rclpy.try_shutdown(context=ctx)
