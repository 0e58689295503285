using System;
using System.Collections.Concurrent;
using System.Collections.Generic;
using System.Linq;
using System.Threading;
using Newtonsoft.Json.Linq;

namespace Comanip.Headset.Protocol
{
    /// <summary>Where the request link is.</summary>
    public enum LinkState
    {
        /// <summary>Not connected (before the first Connect, or after a loss until the next).</summary>
        Idle,
        /// <summary>hello sent, waiting for welcome.</summary>
        AwaitingWelcome,
        /// <summary>welcome accepted: heartbeats, clock sync and answers flow.</summary>
        Ready,
        /// <summary>The server refused the hello (or chose a version this client does not speak); retried slowly.</summary>
        Refused,
    }

    public enum LinkEventKind
    {
        Connected,
        Disconnected,
        Refused,
        ClockEstimated,
        AnswerAcked,
        AlignmentResult,
        Rejected,
    }

    /// <summary>Something the main thread should hear about. Only the fields of its Kind are set.</summary>
    public sealed class LinkEvent
    {
        public LinkEventKind Kind;
        public string Detail = "";
        public WelcomeMsg Welcome;
        public ClockEstimate Clock;
        public long AnswerId;
        public string AnswerType;
        public bool Ok;
        public AlignmentResultMsg Alignment;
    }

    /// <summary>Timings of the link. Defaults suit a headset on a lab LAN.</summary>
    public sealed class HeadsetLinkOptions
    {
        /// <summary>Device name sent in hello, e.g. headset-1. Never a person's name.</summary>
        public string ClientId = "headset-1";
        public string Role = "headset";
        public string Software = "comanip-unity 0.1.0";
        /// <summary>hello is repeated after this long without a welcome (docs/protocol.md: every 1 s).</summary>
        public long HelloTimeoutNs = 1000000000L;
        /// <summary>Longest wait between hello attempts: the wait doubles from HelloTimeoutNs up to this.</summary>
        public long MaxRetryNs = 1000000000L;
        /// <summary>When the socket could not take the hello (no connection yet), try again this soon instead of HelloTimeoutNs.</summary>
        public long HelloResendAfterSendFailureNs = 50000000L;
        public long RefusedRetryNs = 10000000000L;
        public int ClockBurstSize = 8;
        public long ClockPingSpacingNs = 50000000L;
        public long ClockPingTimeoutNs = 500000000L;
        /// <summary>Clock bursts repeat at this period so drift is tracked through a session.</summary>
        public long ClockResyncNs = 30000000000L;
        /// <summary>The server is lost after this many heartbeat intervals without any answer (at least MinLinkTimeoutNs).</summary>
        public int LinkTimeoutHeartbeats = 4;
        public long MinLinkTimeoutNs = 1000000000L;
        /// <summary>Heartbeat status turns "main_thread_stalled" when the app's main thread has not beaten for this long.</summary>
        public long MainThreadStallNs = 1000000000L;
    }

    /// <summary>
    /// The headset's side of the protocol as a state machine with no sockets (the h11 shape):
    /// frames and the time go in, frames to send and events come out. The transport (NetMQ in
    /// Unity, anything in tests) owns the sockets and calls the I/O methods from ONE thread:
    /// <see cref="Connect"/>, <see cref="OnRequestFrame"/>, <see cref="OnStreamFrame"/>,
    /// <see cref="Tick"/>, <see cref="TryTakeOutgoing"/>, <see cref="Goodbye"/>. The app calls the
    /// thread-safe ones from its main thread: <see cref="Submit"/>, <see cref="MainThreadBeat"/>,
    /// <see cref="TryDequeueEvent"/> and <see cref="Stream"/>.Drain().
    /// </summary>
    public sealed class HeadsetLink
    {
        private sealed class Pending
        {
            public long Id;
            public string Type;
            public JObject Payload;
            public long? Seq;
        }

        /// <summary>Start of the ack reason the server gives a request from a connection it has not welcomed (server.NOT_WELCOMED).</summary>
        public const string NotWelcomed = "not_welcomed";

        private static readonly HashSet<string> LinkOwnedTypes = new HashSet<string> { "hello", "heartbeat", "clock_ping", "clock_pong", "goodbye" };

        private readonly HeadsetLinkOptions _opt;
        private readonly Func<long> _clockNs;
        private readonly MessageEncoder _encoder;
        private readonly Inbox _requests;
        private readonly Inbox _stream;
        private readonly Queue<byte[]> _outgoing = new Queue<byte[]>();
        private readonly ConcurrentQueue<LinkEvent> _events = new ConcurrentQueue<LinkEvent>();
        private readonly ConcurrentQueue<Pending> _submitted = new ConcurrentQueue<Pending>();
        private readonly List<Pending> _pending = new List<Pending>();

        private volatile LinkState _state = LinkState.Idle;
        private long _helloSentNs;
        private bool _fastResendArmed;
        private long _helloTimeoutNs;
        private long _refusedRetryAtNs;
        private long _lastHeardNs;
        private long _heartbeatIntervalNs;
        private long _nextHeartbeatNs;
        private ClockBurst _burst;
        private long _nextBurstNs;
        private long _nextPingNs;
        private long _pingId;
        private long _answerIds;
        private long _mainBeatNs;
        private long? _lastRejectEventNs;
        private ClockEstimate? _clock;
        private readonly object _clockLock = new object();

        public HeadsetLink(HeadsetLinkOptions options, Func<long> clockNs)
        {
            _opt = options;
            _clockNs = clockNs;
            _encoder = new MessageEncoder(clockNs);
            _helloTimeoutNs = options.HelloTimeoutNs;
            _requests = new Inbox(ProtocolConstants.RequestLink, InboundTypes(ProtocolConstants.RequestLink));
            _stream = new Inbox(ProtocolConstants.StreamLink, InboundTypes(ProtocolConstants.StreamLink));
            Stream = new TopicMailbox<Envelope>(new Dictionary<string, TopicPolicy>
            {
                { "ui_prompt", TopicPolicy.Queue }, { "tlx_prompt", TopicPolicy.Queue }, { "survey_prompt", TopicPolicy.Queue },
            });
        }

        /// <summary>Types the server sends on a link, from the schemas' x-links and x-direction.</summary>
        public static List<string> InboundTypes(string link)
        {
            return MessageSchemas.Links.Where(kv => kv.Value.Contains(link))
                .Select(kv => kv.Key)
                .Where(t => MessageSchemas.Directions[t].StartsWith("server", StringComparison.Ordinal) || MessageSchemas.Directions[t] == "either")
                .OrderBy(t => t, StringComparer.Ordinal)
                .ToList();
        }

        /// <summary>Validated stream messages (cmo_pose, task_goal, prompts, session_state, ...), newest per topic.</summary>
        public TopicMailbox<Envelope> Stream { get; private set; }

        public LinkState State
        {
            get { return _state; }
        }

        public int ConnectAttempts { get; private set; }
        public int? Version { get; private set; }
        public string ServerId { get; private set; }
        public string SessionId { get; private set; }
        public Inbox RequestInbox { get { return _requests; } }
        public Inbox StreamInbox { get { return _stream; } }

        /// <summary>Latest own estimate of server clock - headset clock (null before the first burst).</summary>
        public ClockEstimate? ClockOffset
        {
            get { lock (_clockLock) return _clock; }
        }

        /// <summary>Answers submitted and not yet acknowledged (they survive reconnects and are re-sent).</summary>
        public int PendingAnswers
        {
            get { lock (_pending) return _pending.Count + _submitted.Count; }
        }

        // ---- thread-safe side ------------------------------------------------------------------

        /// <summary>
        /// Queue an answer (tlx_answer, survey_answer, alignment_points). It is validated here, on the
        /// caller's thread, so a bad answer throws at the UI that built it; it is sent once the link is
        /// ready and re-sent after a reconnect until the server answers. Returns an id that the
        /// AnswerAcked / AlignmentResult event carries.
        /// </summary>
        public long Submit(string type, object payload)
        {
            if (LinkOwnedTypes.Contains(type))
                throw new ArgumentException(type + " is sent by the link itself");
            string[] links;
            if (!MessageSchemas.Links.TryGetValue(type, out links) || !links.Contains(ProtocolConstants.RequestLink)
                || MessageSchemas.Directions[type].StartsWith("server", StringComparison.Ordinal))
                throw new ArgumentException(type + " is not a request the headset sends");
            JObject body = Codec.ToPayload(payload);
            Codec.CheckPayload(type, body);
            var p = new Pending { Id = Interlocked.Increment(ref _answerIds), Type = type, Payload = body };
            _submitted.Enqueue(p);
            return p.Id;
        }

        /// <summary>The app's main thread calls this every frame; heartbeats then tell the server whether the app (not just its socket thread) runs.</summary>
        public void MainThreadBeat(long nowNs)
        {
            Interlocked.Exchange(ref _mainBeatNs, nowNs);
        }

        public bool TryDequeueEvent(out LinkEvent ev)
        {
            return _events.TryDequeue(out ev);
        }

        // ---- I/O-thread side -------------------------------------------------------------------

        /// <summary>Say hello (first contact, or again after a loss, a refusal or a hello without answer).</summary>
        public void Connect(long nowNs)
        {
            if (_state != LinkState.AwaitingWelcome)
                _fastResendArmed = true;
            _state = LinkState.AwaitingWelcome;
            _helloSentNs = nowNs;
            ConnectAttempts++;
            var supported = ProtocolConstants.SupportedVersions;
            Send("hello", new HelloMsg
            {
                ClientId = _opt.ClientId,
                Role = _opt.Role,
                MinVersion = supported.Min(),
                MaxVersion = supported.Max(),
                Software = _opt.Software,
            });
        }

        /// <summary>
        /// Leaving on purpose (app quit): tell the server so it stops waiting. Returns false when
        /// there is nobody to tell (not connected); otherwise the server's ack sets <see cref="GoodbyeAcked"/>.
        /// </summary>
        public bool Goodbye(string reason)
        {
            bool sent = _state == LinkState.Ready;
            if (sent)
                Send("goodbye", new GoodbyeMsg { ClientId = _opt.ClientId, Reason = reason });
            _state = LinkState.Idle;
            return sent;
        }

        /// <summary>The server acknowledged our goodbye (so nothing is left to deliver before closing).</summary>
        public bool GoodbyeAcked
        {
            get { return _goodbyeAcked; }
            private set { _goodbyeAcked = value; }
        }

        private volatile bool _goodbyeAcked;

        /// <summary>
        /// The transport could not hand a frame to its socket (ZMQ_IMMEDIATE: no connection yet).
        /// Lost heartbeats do not matter, but a lost hello would cost a whole retry interval, so
        /// while waiting for the welcome the hello goes again soon.
        /// </summary>
        public void OnSendFailed(long nowNs)
        {
            if (_state == LinkState.AwaitingWelcome && _fastResendArmed)
            {
                _fastResendArmed = false; // once per round of hellos: a server that is down is not polled at 20 Hz
                _helloSentNs = Math.Min(_helloSentNs, nowNs - _helloTimeoutNs + _opt.HelloResendAfterSendFailureNs);
            }
        }

        public bool TryTakeOutgoing(out byte[] frame)
        {
            if (_outgoing.Count == 0)
            {
                frame = null;
                return false;
            }
            frame = _outgoing.Dequeue();
            return true;
        }

        /// <summary>One frame from the DEALER (the server's replies and pings), stamped on receipt.</summary>
        public void OnRequestFrame(byte[] data, long receivedNs)
        {
            Envelope env = _requests.Accept(data, receivedNs);
            if (env == null)
            {
                ReportReject(_requests, receivedNs);
                return;
            }
            _lastHeardNs = receivedNs;
            try
            {
                Handle(env, receivedNs);
            }
            catch (ProtocolException exc)
            {
                _requests.Reject(exc.Reason, exc.Message);
                ReportReject(_requests, receivedNs);
            }
        }

        /// <summary>One [topic, envelope] message from the SUB socket.</summary>
        public void OnStreamFrame(string topic, byte[] data, long receivedNs)
        {
            Envelope env = _stream.Accept(data, receivedNs);
            if (env != null && env.Type != topic)
            {
                _stream.Reject(RejectReasons.Malformed, "topic frame '" + topic + "' does not match type '" + env.Type + "'");
                env = null;
            }
            if (env == null)
            {
                ReportReject(_stream, receivedNs);
                return;
            }
            Stream.Put(topic, env);
        }

        /// <summary>
        /// Advance timers: hello retries, heartbeats, clock bursts, answers, loss detection. The
        /// sockets are kept across a loss (ZeroMQ reconnects them by itself): the link only says
        /// hello again until it is welcomed.
        /// </summary>
        public void Tick(long nowNs)
        {
            Pending sub;
            while (_submitted.TryDequeue(out sub))
                lock (_pending) _pending.Add(sub);
            switch (_state)
            {
                case LinkState.AwaitingWelcome:
                    if (nowNs - _helloSentNs > _helloTimeoutNs)
                    {
                        _helloTimeoutNs = Math.Min(_helloTimeoutNs * 2, _opt.MaxRetryNs);
                        Connect(nowNs);
                    }
                    return;
                case LinkState.Refused:
                    if (nowNs >= _refusedRetryAtNs)
                        Connect(nowNs);
                    return;
                case LinkState.Ready:
                    long timeout = Math.Max(_opt.MinLinkTimeoutNs, _opt.LinkTimeoutHeartbeats * _heartbeatIntervalNs);
                    if (nowNs - _lastHeardNs > timeout)
                    {
                        Lose("no answer from " + ServerId + " for " + (nowNs - _lastHeardNs) / 1000000 + " ms");
                        Connect(nowNs);
                        return;
                    }
                    SendUnsentAnswers();
                    if (nowNs >= _nextHeartbeatNs)
                    {
                        Send("heartbeat", new HeartbeatMsg { ClientId = _opt.ClientId, Status = HeartbeatStatus(nowNs) });
                        _nextHeartbeatNs = nowNs + _heartbeatIntervalNs;
                    }
                    TickClock(nowNs);
                    return;
            }
        }

        // ---- internals -------------------------------------------------------------------------

        private void Send(string type, object payload)
        {
            _outgoing.Enqueue(_encoder.Encode(type, payload));
        }

        private string HeartbeatStatus(long nowNs)
        {
            long beat = Interlocked.Read(ref _mainBeatNs);
            if (beat != 0 && nowNs - beat > _opt.MainThreadStallNs)
                return "main_thread_stalled";
            return "ok";
        }

        private void Emit(LinkEvent ev)
        {
            _events.Enqueue(ev);
        }

        private void ReportReject(Inbox inbox, long nowNs)
        {
            // one event per second at most: a misbehaving peer must not flood the main thread's log
            if (_lastRejectEventNs.HasValue && nowNs - _lastRejectEventNs.Value < 1000000000L)
                return;
            _lastRejectEventNs = nowNs;
            Emit(new LinkEvent { Kind = LinkEventKind.Rejected, Detail = inbox.LastRejectReason + ": " + inbox.LastRejectDetail });
        }

        private void Lose(string why)
        {
            _state = LinkState.Idle;
            _burst = null;
            lock (_pending)
                foreach (var p in _pending)
                    p.Seq = null; // re-sent, with a new seq, after the next welcome
            Emit(new LinkEvent { Kind = LinkEventKind.Disconnected, Detail = why });
        }

        private void SendUnsentAnswers()
        {
            lock (_pending)
                foreach (var p in _pending)
                    if (!p.Seq.HasValue)
                    {
                        p.Seq = _encoder.NextSeq;
                        Send(p.Type, p.Payload);
                    }
        }

        private void Handle(Envelope env, long rxNs)
        {
            switch (env.Type)
            {
                case "clock_ping":
                    var ping = env.PayloadAs<ClockPingMsg>();
                    long t3 = _clockNs();
                    Send("clock_pong", new ClockPongMsg { PingId = ping.PingId, T1Ns = ping.T1Ns, T2Ns = rxNs, T3Ns = Math.Max(t3, rxNs) });
                    return;
                case "welcome":
                    if (_state == LinkState.AwaitingWelcome)
                        OnWelcome(env.PayloadAs<WelcomeMsg>(), rxNs);
                    return;
                case "clock_pong":
                    var pong = env.PayloadAs<ClockPongMsg>();
                    if (_burst != null)
                        _burst.PongReceived(pong.PingId, pong.T1Ns, pong.T2Ns, pong.T3Ns, rxNs);
                    return;
                case "ack":
                    var ack = env.PayloadAs<AckMsg>();
                    if (!ack.Ok && ack.Reason.StartsWith(NotWelcomed, StringComparison.Ordinal))
                    {
                        // The server no longer knows this connection (it restarted, or dropped us):
                        // everything unacknowledged goes again after a fresh hello on the same socket.
                        if (_state == LinkState.Ready)
                        {
                            Lose("server " + ServerId + " no longer knows this headset (" + ack.Reason + "); saying hello again");
                            Connect(rxNs);
                        }
                        return;
                    }
                    if (ack.AckType == "goodbye")
                        GoodbyeAcked = true;
                    Pending acked = TakePending(p => p.Seq == ack.AckSeq);
                    if (acked != null)
                        Emit(new LinkEvent { Kind = LinkEventKind.AnswerAcked, AnswerId = acked.Id, AnswerType = acked.Type, Ok = ack.Ok, Detail = ack.Reason });
                    return;
                case "alignment_result":
                    var result = env.PayloadAs<AlignmentResultMsg>();
                    Pending fit = TakePending(p => p.Type == "alignment_points" && p.Seq.HasValue);
                    Emit(new LinkEvent
                    {
                        Kind = LinkEventKind.AlignmentResult, Alignment = result, Ok = result.Ok, Detail = result.Reason,
                        AnswerId = fit == null ? 0 : fit.Id, AnswerType = "alignment_points",
                    });
                    return;
            }
        }

        private Pending TakePending(Func<Pending, bool> match)
        {
            lock (_pending)
            {
                Pending p = _pending.FirstOrDefault(match);
                if (p != null)
                    _pending.Remove(p);
                return p;
            }
        }

        private void OnWelcome(WelcomeMsg welcome, long rxNs)
        {
            string problem = VersionNegotiation.CheckWelcome(welcome);
            ServerId = welcome.ServerId;
            if (problem != null)
            {
                _state = LinkState.Refused;
                _refusedRetryAtNs = rxNs + _opt.RefusedRetryNs;
                Emit(new LinkEvent { Kind = LinkEventKind.Refused, Detail = problem, Welcome = welcome });
                return;
            }
            Version = (int)welcome.Version.Value;
            _encoder.Version = Version.Value;
            SessionId = welcome.SessionId;
            _heartbeatIntervalNs = welcome.HeartbeatIntervalMs * 1000000L;
            _nextHeartbeatNs = rxNs + _heartbeatIntervalNs;
            _helloTimeoutNs = _opt.HelloTimeoutNs;
            _nextBurstNs = rxNs;
            _state = LinkState.Ready;
            Emit(new LinkEvent { Kind = LinkEventKind.Connected, Welcome = welcome, Detail = "protocol v" + Version + " with " + ServerId });
            SendUnsentAnswers();
        }

        private void TickClock(long nowNs)
        {
            if (_burst == null)
            {
                if (nowNs < _nextBurstNs)
                    return;
                _burst = new ClockBurst(_opt.ClockBurstSize);
                _nextPingNs = nowNs;
            }
            _burst.Expire(nowNs, _opt.ClockPingTimeoutNs);
            if (_burst.WantsPing && nowNs >= _nextPingNs)
            {
                long id = _pingId++;
                long t1 = _clockNs();
                Send("clock_ping", new ClockPingMsg { PingId = id, T1Ns = t1 });
                _burst.PingSent(id, t1);
                _nextPingNs = nowNs + _opt.ClockPingSpacingNs;
            }
            if (_burst.Done)
            {
                ClockEstimate? est = _burst.Estimate();
                _burst = null;
                _nextBurstNs = nowNs + _opt.ClockResyncNs;
                if (est.HasValue)
                {
                    lock (_clockLock) _clock = est;
                    Emit(new LinkEvent { Kind = LinkEventKind.ClockEstimated, Clock = est.Value });
                }
            }
        }
    }
}
