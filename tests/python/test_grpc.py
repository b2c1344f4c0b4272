"""The gRPC port from a real grpcio client: the standard health service, server reflection (v1
and v1alpha) describing exactly the sdvt.v1 API generated from proto/, and a short session."""

from __future__ import annotations

import grpc
import pytest
from conftest import OBS_DIM
from google.protobuf import descriptor_pb2


@pytest.fixture
def server(start_server, checkpoint):
    return start_server("--model", f"m={checkpoint}")


def test_health_reports_serving(server, stubs):
    with grpc.insecure_channel(server.grpc) as channel:
        health = stubs.health_grpc.HealthStub(channel)
        serving = stubs.health.HealthCheckResponse.SERVING
        for service in ["", "sdvt.v1.PolicyService"]:
            reply = health.Check(stubs.health.HealthCheckRequest(service=service), timeout=10)
            assert reply.status == serving, service
        with pytest.raises(grpc.RpcError) as err:
            health.Check(stubs.health.HealthCheckRequest(service="no.such.Service"), timeout=10)
        assert err.value.code() == grpc.StatusCode.NOT_FOUND


def _reflect(stub, module, **request):
    replies = list(stub.ServerReflectionInfo(iter([module.ServerReflectionRequest(**request)]), timeout=10))
    assert len(replies) == 1
    return replies[0]


@pytest.mark.parametrize("version", ["v1", "v1alpha"])
def test_reflection_describes_the_served_api(server, stubs, version):
    module = stubs.reflection if version == "v1" else stubs.reflection_alpha
    grpc_module = stubs.reflection_grpc if version == "v1" else stubs.reflection_alpha_grpc
    with grpc.insecure_channel(server.grpc) as channel:
        stub = grpc_module.ServerReflectionStub(channel)
        listed = _reflect(stub, module, list_services="")
        names = {s.name for s in listed.list_services_response.service}
        assert {"sdvt.v1.PolicyService", "grpc.health.v1.Health"} <= names, names

        reply = _reflect(stub, module, file_containing_symbol="sdvt.v1.PolicyService")
        files = [
            descriptor_pb2.FileDescriptorProto.FromString(b)
            for b in reply.file_descriptor_response.file_descriptor_proto
        ]
        served = next(f for f in files if f.package == "sdvt.v1")
        (service,) = [s for s in served.service if s.name == "PolicyService"]
        ours = stubs.policy.DESCRIPTOR.services_by_name["PolicyService"]
        assert [m.name for m in service.method] == [m.name for m in ours.methods]
        assert {m.name for m in served.message_type} == set(stubs.policy.DESCRIPTOR.message_types_by_name)

        # tonic-reflection answers an unknown symbol with a NOT_FOUND status.
        with pytest.raises(grpc.RpcError) as err:
            _reflect(stub, module, file_containing_symbol="sdvt.v1.Nope")
        assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_a_session_from_python(server, stubs):
    pb = stubs.policy
    with grpc.insecure_channel(server.grpc) as channel:
        client = stubs.policy_grpc.PolicyServiceStub(channel)
        created = client.CreateSession(pb.CreateSessionRequest(model="m", seed=3), timeout=10)
        assert created.epoch == 1 and len(created.prior.omega_y) == 5
        obs = [0.1] * OBS_DIM
        first = client.Step(
            pb.StepRequest(session_id=created.session_id, epoch=1, seq=0, obs=obs, episode_start=True), timeout=10
        )
        assert len(first.action) == 2 and all(-1.0 <= a <= 1.0 for a in first.action)
        assert list(first.belief.omega_y) == pytest.approx(list(created.prior.omega_y), abs=1e-6)
        with pytest.raises(grpc.RpcError) as err:
            client.Step(pb.StepRequest(session_id=created.session_id, epoch=1, seq=1, obs=obs[:3], reward=0.0))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert dict(err.value.trailing_metadata())["sdvt-error-field"] == "obs"
        # A streamed step.
        responses = list(
            client.StepStream(
                iter([pb.StepRequest(session_id=created.session_id, epoch=1, seq=1, obs=obs, reward=1.0)]), timeout=10
            )
        )
        assert [r.seq for r in responses] == [1] and responses[0].steps == 1
        closed = client.CloseSession(pb.CloseSessionRequest(session_id=created.session_id), timeout=10)
        assert closed.steps == 1
        with pytest.raises(grpc.RpcError) as err:
            client.GetSession(pb.GetSessionRequest(session_id=created.session_id), timeout=10)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
