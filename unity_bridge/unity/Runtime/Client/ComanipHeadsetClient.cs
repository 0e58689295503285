using System;
using Comanip.Headset.Protocol;
using NetMQ;
using UnityEngine;
using UnityEngine.Events;

namespace Comanip.Headset.Client
{
    [Serializable] public sealed class StringEvent : UnityEvent<string> { }
    [Serializable] public sealed class FloatEvent : UnityEvent<float> { }
    [Serializable] public sealed class BoolEvent : UnityEvent<bool> { }
    /// <summary>(text, seconds): "go" with the task time at go, or a pause with the seconds left.</summary>
    [Serializable] public sealed class TextSecondsEvent : UnityEvent<string, float> { }
    /// <summary>(ok, RMS residual in metres, reason) of a frame-alignment fit.</summary>
    [Serializable] public sealed class AlignmentEvent : UnityEvent<bool, float, string> { }

    /// <summary>
    /// Drop-in headset client: connects to the comanip experiment server, keeps the goal and live
    /// CMO transforms where the server says, and raises the events a study UI binds to.
    /// Sockets live on a NetMQ poller thread (<see cref="NetMqHeadsetTransport"/>); this component
    /// only drains thread-safe queues in Update, so the main thread never blocks on the network.
    /// </summary>
    [AddComponentMenu("Comanip/Headset Client")]
    [DisallowMultipleComponent]
    public sealed class ComanipHeadsetClient : MonoBehaviour
    {
        [Header("Experiment server")]
        [Tooltip("Host of the experiment server. Anything but loopback needs the CURVE keys below.")]
        public string serverHost = "127.0.0.1";
        public int streamPort = 5560;
        public int requestPort = 5561;
        [Tooltip("Device name, e.g. headset-1. Never a person's name.")]
        public string clientId = "headset-1";

        [Header("CURVE (Z85, 40 characters each; from `comanip keys`)")]
        public string serverPublicKey = "";
        public string headsetSecretKey = "";
        public string headsetPublicKey = "";

        [Header("Scene")]
        [Tooltip("Parent of both CMOs: the tracking (VIVE) world placed in the headset's space. Set by an accepted alignment.")]
        public Transform trackingRoot;
        [Tooltip("The opaque goal CMO; deactivated while the server shows no goal.")]
        public Transform goalCmo;
        [Tooltip("The transparent CMO that follows the real one.")]
        public Transform liveCmo;
        [Tooltip("CMO top size for the corner offsets used by AddAlignmentCorner, metres.")]
        public float cmoLengthM = 1.37f;
        public float cmoWidthM = 0.55f;

        [Header("Link events")]
        public UnityEvent onConnected = new UnityEvent();
        public StringEvent onDisconnected = new StringEvent();
        public StringEvent onRefused = new StringEvent();

        [Header("Study events")]
        public StringEvent onInstruction = new StringEvent();
        public TextSecondsEvent onGo = new TextSecondsEvent();
        public FloatEvent onTaskTimer = new FloatEvent();
        public TextSecondsEvent onPause = new TextSecondsEvent();
        public UnityEvent onPromptCleared = new UnityEvent();
        public BoolEvent onSessionPaused = new BoolEvent();
        public AlignmentEvent onAlignment = new AlignmentEvent();

        /// <summary>A NASA-TLX is due: show the six subscales (and the pairs when weighted), then call SendTlxAnswer.</summary>
        public event Action<TlxPromptMsg> TlxPromptReceived;
        /// <summary>A questionnaire is due: show its items, then call SendSurveyAnswer.</summary>
        public event Action<SurveyPromptMsg> SurveyPromptReceived;
        public event Action<SessionStateMsg> SessionStateReceived;
        public event Action<TaskGoalMsg> TaskGoalReceived;
        /// <summary>(answer id from Send*, accepted, reason): the server's verdict on an answer.</summary>
        public event Action<long, bool, string> AnswerAcknowledged;

        private HeadsetLink _link;
        private HeadsetView _view;
        private IHeadsetTransport _transport;
        private readonly AlignmentCollector _alignment = new AlignmentCollector();

        public LinkState State
        {
            get { return _link == null ? LinkState.Idle : _link.State; }
        }

        /// <summary>This headset's estimate of server clock minus headset clock, ns (null before the first burst).</summary>
        public long? ClockOffsetNs
        {
            get { return _link == null || !_link.ClockOffset.HasValue ? (long?)null : _link.ClockOffset.Value.OffsetNs; }
        }

        public int AlignmentPairs
        {
            get { return _alignment.Count; }
        }

        private void Awake()
        {
            // Before any socket exists: managed sockets instead of IOCP (Windows editor freezes) and the
            // path that works on Android/IL2CPP players (zeromq/netmq#422).
            NetMqHeadsetTransport.ForceManagedSockets();
            _link = new HeadsetLink(new HeadsetLinkOptions { ClientId = clientId }, MonotonicClock.NowNs);
            _view = new HeadsetView();
            _view.LiveCmoPose += pose => Place(liveCmo, pose);
            _view.GoalCmo += (visible, pose, goal) =>
            {
                if (goalCmo != null)
                {
                    goalCmo.gameObject.SetActive(visible);
                    if (visible)
                        Place(goalCmo, pose);
                }
                if (TaskGoalReceived != null)
                    TaskGoalReceived(goal);
            };
            _view.Instruction += text => onInstruction.Invoke(text);
            _view.Go += (text, t) => onGo.Invoke(text, (float)t);
            _view.TaskTime += t => onTaskTimer.Invoke((float)t);
            _view.PauseCountdown += (text, left) => onPause.Invoke(text, (float)left);
            _view.PromptCleared += () => onPromptCleared.Invoke();
            _view.PausedChanged += paused => onSessionPaused.Invoke(paused);
            _view.TlxPrompt += p => { if (TlxPromptReceived != null) TlxPromptReceived(p); };
            _view.SurveyPrompt += p => { if (SurveyPromptReceived != null) SurveyPromptReceived(p); };
            _view.SessionState += s => { if (SessionStateReceived != null) SessionStateReceived(s); };
        }

        private void OnEnable()
        {
            try
            {
                var endpoint = new HeadsetEndpoint
                {
                    Host = serverHost, StreamPort = streamPort, RequestPort = requestPort,
                    Curve = CurveKeys.Decide(serverHost, serverPublicKey, headsetSecretKey, headsetPublicKey),
                };
                _transport = new NetMqHeadsetTransport(_link, endpoint);
                _transport.Start();
            }
            catch (Exception exc)
            {
                Debug.LogError("Comanip headset client: cannot connect to " + serverHost + ": " + exc.Message, this);
                onRefused.Invoke(exc.Message);
                StopTransport();
            }
        }

        private void Update()
        {
            long now = MonotonicClock.NowNs();
            _link.MainThreadBeat(now);
            LinkEvent ev;
            while (_link.TryDequeueEvent(out ev))
                Raise(ev);
            foreach (Envelope env in _link.Stream.Drain())
            {
                try
                {
                    _view.Dispatch(env, now);
                }
                catch (Exception exc)
                {
                    // a handler bound by the app threw: report it, keep the link running
                    Debug.LogException(exc, this);
                }
            }
            _view.Tick(now);
            string error = _transport != null ? _transport.TakeError() : null;
            if (error != null)
                Debug.LogWarning("Comanip headset client: " + error, this);
        }

        private void Raise(LinkEvent ev)
        {
            switch (ev.Kind)
            {
                case LinkEventKind.Connected:
                    Debug.Log("Comanip headset client: connected, " + ev.Detail, this);
                    onConnected.Invoke();
                    break;
                case LinkEventKind.Disconnected:
                    Debug.LogWarning("Comanip headset client: " + ev.Detail + "; reconnecting", this);
                    onDisconnected.Invoke(ev.Detail);
                    break;
                case LinkEventKind.Refused:
                    Debug.LogError("Comanip headset client: " + ev.Detail, this);
                    onRefused.Invoke(ev.Detail);
                    break;
                case LinkEventKind.AnswerAcked:
                    if (!ev.Ok)
                        Debug.LogWarning("Comanip headset client: server refused " + ev.AnswerType + ": " + ev.Detail, this);
                    if (AnswerAcknowledged != null)
                        AnswerAcknowledged(ev.AnswerId, ev.Ok, ev.Detail);
                    break;
                case LinkEventKind.AlignmentResult:
                    if (ev.Ok && trackingRoot != null)
                        Place(trackingRoot, AlignmentCollector.TrackingRootPose(ev.Alignment));
                    onAlignment.Invoke(ev.Ok, (float)ev.Alignment.RmsResidualM, ev.Detail);
                    break;
                case LinkEventKind.Rejected:
                    Debug.LogWarning("Comanip headset client: rejected a frame from the server: " + ev.Detail, this);
                    break;
            }
        }

        /// <summary>Unity's own types from the protocol layer's doubles; the frame change already happened in ProtocolFrames.</summary>
        private static void Place(Transform t, Pose3d pose)
        {
            if (t == null)
                return;
            t.localPosition = new Vector3((float)pose.Position.X, (float)pose.Position.Y, (float)pose.Position.Z);
            t.localRotation = new Quaternion((float)pose.Orientation.X, (float)pose.Orientation.Y, (float)pose.Orientation.Z, (float)pose.Orientation.W);
        }

        /// <summary>Queue a NASA-TLX answer (validated now: a rating off the 0..100 step-5 grid throws). Returns its id.</summary>
        public long SendTlxAnswer(TlxAnswerMsg answer)
        {
            return _link.Submit("tlx_answer", answer);
        }

        /// <summary>Queue a questionnaire answer (item id -> scale point). Returns its id.</summary>
        public long SendSurveyAnswer(SurveyAnswerMsg answer)
        {
            return _link.Submit("survey_answer", answer);
        }

        /// <summary>
        /// Record an alignment pair: a CMO corner (0..3: front-left, front-right, back-right,
        /// back-left) at the CMO's current tracked pose, and where the controller touching it is,
        /// in world space (converted into the tracking root's parent space, i.e. the headset's).
        /// </summary>
        public void AddAlignmentCorner(int corner, Vector3 controllerWorldPosition)
        {
            if (_view.LatestCmoPose == null)
                throw new InvalidOperationException("no CMO pose received yet");
            Vec3d offset = AlignmentCollector.CmoCorners(cmoLengthM, cmoWidthM)[corner];
            _alignment.AddCmoPoint(_view.LatestCmoPose, offset, HeadsetPoint(controllerWorldPosition));
        }

        /// <summary>Record an alignment pair from a tracking-world point (protocol frame) and a world-space point.</summary>
        public void AddAlignmentPair(Vec3d trackingPoint, Vector3 worldPosition)
        {
            _alignment.Add(trackingPoint, HeadsetPoint(worldPosition));
        }

        private Vec3d HeadsetPoint(Vector3 world)
        {
            Transform space = trackingRoot != null ? trackingRoot.parent : null;
            Vector3 p = space != null ? space.InverseTransformPoint(world) : world;
            return new Vec3d(p.x, p.y, p.z);
        }

        /// <summary>Send the collected pairs for a fit; the answer raises onAlignment and, if accepted, moves the tracking root.</summary>
        public long SendAlignment()
        {
            long id = _link.Submit("alignment_points", _alignment.Build());
            _alignment.Clear();
            return id;
        }

        public void ClearAlignment()
        {
            _alignment.Clear();
        }

        private void StopTransport()
        {
            if (_transport != null)
            {
                _transport.Dispose();
                _transport = null;
            }
        }

        private void OnDisable()
        {
            StopTransport();
        }

        private void OnApplicationQuit()
        {
            StopTransport();
            // Every socket is disposed by now, so this returns promptly; it stops NetMQ's threads
            // before Unity unloads the domain (the editor freezes otherwise).
            NetMQConfig.Cleanup();
        }
    }
}
