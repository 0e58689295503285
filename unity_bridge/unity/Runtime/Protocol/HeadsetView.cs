using System;
using System.Collections.Generic;

namespace Comanip.Headset.Protocol
{
    /// <summary>
    /// Elapsed task time between the server's timer prompts, so a UI can show a smoothly running
    /// clock: the server's value is the truth, the local clock only fills the gaps.
    /// </summary>
    public sealed class TaskTimer
    {
        private double _baseS;
        private long _baseNs;

        public bool Running { get; private set; }

        public void Sync(double elapsedS, long nowNs)
        {
            _baseS = elapsedS;
            _baseNs = nowNs;
            Running = true;
        }

        /// <summary>Freeze at the current value (task over, pause, or operator pause).</summary>
        public void Stop(long nowNs)
        {
            if (Running)
                _baseS = Elapsed(nowNs);
            Running = false;
        }

        public double Elapsed(long nowNs)
        {
            return Running ? _baseS + (nowNs - _baseNs) / 1e9 : _baseS;
        }
    }

    /// <summary>
    /// Turns stream messages into the events a headset UI binds to, with poses already in Unity's
    /// frame. Pure and single-threaded: the Unity component calls <see cref="Dispatch"/> for each
    /// drained message and <see cref="Tick"/> once per frame, on the main thread.
    /// </summary>
    public sealed class HeadsetView
    {
        private readonly TaskTimer _timer = new TaskTimer();
        private readonly Dictionary<string, KeyValuePair<long, long>> _lastOfTopic =
            new Dictionary<string, KeyValuePair<long, long>>();  // topic -> (seq, stamp_ns) last applied
        private bool? _paused;

        /// <summary>The live (transparent) CMO pose, Unity frame, relative to the tracking root.</summary>
        public event Action<Pose3d> LiveCmoPose;
        /// <summary>The goal (opaque) CMO: shown with its Unity pose, or hidden (false, default pose) when the goal is null.</summary>
        public event Action<bool, Pose3d, TaskGoalMsg> GoalCmo;
        /// <summary>Every ui_prompt as received; the kind-specific events below follow it.</summary>
        public event Action<UiPromptMsg> UiPrompt;
        public event Action<string> Instruction;
        /// <summary>"go": text to show and the task time at go (normally 0).</summary>
        public event Action<string, double> Go;
        /// <summary>Elapsed task seconds, raised every frame while the task timer runs.</summary>
        public event Action<double> TaskTime;
        /// <summary>Pause between tasks: text and seconds left.</summary>
        public event Action<string, double> PauseCountdown;
        public event Action PromptCleared;
        public event Action<TlxPromptMsg> TlxPrompt;
        public event Action<SurveyPromptMsg> SurveyPrompt;
        public event Action<SessionStateMsg> SessionState;
        /// <summary>The operator paused (true) or resumed (false) the session.</summary>
        public event Action<bool> PausedChanged;
        /// <summary>The server's estimate of a peer's clock offset (peer - server), as logged by the recorder.</summary>
        public event Action<ClockOffsetMsg> ServerClockOffset;

        /// <summary>The last live CMO pose as received (protocol frame), e.g. for alignment points; null before the first.</summary>
        public CmoPoseMsg LatestCmoPose { get; private set; }

        public bool TimerRunning
        {
            get { return _timer.Running; }
        }

        public double TaskElapsed(long nowNs)
        {
            return _timer.Elapsed(nowNs);
        }

        public void Dispatch(Envelope env, long nowNs)
        {
            // The server sends a topic's current message again (same seq and stamp) when anyone
            // subscribes and whenever the stream has not carried it for a second: apply it once, so
            // a repeated "go" or pause countdown does not restart a timer (docs/protocol.md).
            KeyValuePair<long, long> last;
            if (_lastOfTopic.TryGetValue(env.Type, out last) && last.Key == env.Seq && last.Value == env.StampNs)
                return;
            _lastOfTopic[env.Type] = new KeyValuePair<long, long>(env.Seq, env.StampNs);
            switch (env.Type)
            {
                case "cmo_pose":
                    LatestCmoPose = env.PayloadAs<CmoPoseMsg>();
                    Raise(LiveCmoPose, ProtocolFrames.ToUnity(LatestCmoPose));
                    break;
                case "task_goal":
                    var goal = env.PayloadAs<TaskGoalMsg>();
                    if (GoalCmo != null)
                        GoalCmo(goal.Goal != null, goal.Goal != null ? ProtocolFrames.ToUnity(goal.Goal) : new Pose3d(new Vec3d(), Quatd.Identity), goal);
                    break;
                case "ui_prompt":
                    OnUiPrompt(env.PayloadAs<UiPromptMsg>(), nowNs);
                    break;
                case "tlx_prompt":
                    Raise(TlxPrompt, env.PayloadAs<TlxPromptMsg>());
                    break;
                case "survey_prompt":
                    Raise(SurveyPrompt, env.PayloadAs<SurveyPromptMsg>());
                    break;
                case "session_state":
                    var state = env.PayloadAs<SessionStateMsg>();
                    Raise(SessionState, state);
                    if (_paused != state.Paused)
                    {
                        _paused = state.Paused;
                        if (state.Paused)
                            _timer.Stop(nowNs);
                        Raise(PausedChanged, state.Paused);
                    }
                    break;
                case "clock_offset":
                    Raise(ServerClockOffset, env.PayloadAs<ClockOffsetMsg>());
                    break;
            }
        }

        /// <summary>Once per frame: the running task timer.</summary>
        public void Tick(long nowNs)
        {
            if (_timer.Running)
                Raise(TaskTime, _timer.Elapsed(nowNs));
        }

        private void OnUiPrompt(UiPromptMsg p, long nowNs)
        {
            Raise(UiPrompt, p);
            switch (p.Kind)
            {
                case UiPromptMsg.KindValues.Instruction:
                    Raise(Instruction, p.Text);
                    break;
                case UiPromptMsg.KindValues.Go:
                    _timer.Sync(p.TimerS ?? 0.0, nowNs);
                    if (Go != null)
                        Go(p.Text, p.TimerS ?? 0.0);
                    break;
                case UiPromptMsg.KindValues.Timer:
                    if (p.TimerS.HasValue)
                        _timer.Sync(p.TimerS.Value, nowNs);
                    break;
                case UiPromptMsg.KindValues.Pause:
                    _timer.Stop(nowNs);
                    if (PauseCountdown != null)
                        PauseCountdown(p.Text, p.CountdownS ?? 0.0);
                    break;
                case UiPromptMsg.KindValues.Clear:
                    _timer.Stop(nowNs);
                    if (PromptCleared != null)
                        PromptCleared();
                    break;
            }
        }

        private static void Raise<T>(Action<T> handler, T value)
        {
            if (handler != null)
                handler(value);
        }
    }
}
